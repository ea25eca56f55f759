"""The deployment runtime (runtime/pyproject.toml): the same package without torch, kept in step with the training one.

CI installs it in a venv without torch and streams an exported zoo entry through it (.ci/runtime); these fast
tests hold what a change here could break first: the versions and pins, the rooms it ships against what its
modules import, and the one-line answers of a torch-free interpreter.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import tomllib
from packaging.requirements import Requirement

import dlfd_lightning
from dlfd_lightning.core.layers import package_root
from dlfd_lightning.core.optional import TRAINING_MODULES

REPO = Path(__file__).resolve().parents[1]
TRAINING = tomllib.loads((REPO / "pyproject.toml").read_text())
RUNTIME = tomllib.loads((REPO / "runtime" / "pyproject.toml").read_text())

# what a torch-free interpreter must run: the ONNX policy, the command line's dispatch, the zoo's verbs
RUNTIME_ENTRY_POINTS = ("dlfd_lightning.apps.deploy.onnx_policy", "dlfd_lightning.main", "dlfd_lightning.commands.zoo")

BLOCK = "import sys; sys.modules.update(dict.fromkeys({blocked!r})); "
"""A prelude that makes the training-only modules unimportable, as in the runtime install."""


def test_both_distributions_carry_the_packages_version() -> None:
    assert RUNTIME["project"]["version"] == TRAINING["project"]["version"] == dlfd_lightning.__version__


def test_the_runtime_pins_are_the_training_packages_own() -> None:
    training = {Requirement(r).name: str(Requirement(r).specifier) for r in TRAINING["project"]["dependencies"]}
    runtime = [Requirement(r) for r in RUNTIME["project"]["dependencies"]]
    runtime += [Requirement(r) for extra in RUNTIME["project"]["optional-dependencies"].values() for r in extra]
    for requirement in runtime:
        assert training.get(requirement.name) == str(requirement.specifier), requirement.name
    assert not {r.name for r in runtime} & {"torch", "lightning", "torchvision"}


def _source(module: str) -> Path:
    """The file of a package module (a package's ``__init__.py``)."""
    path = package_root().parent / module.replace(".", "/")
    return path / "__init__.py" if path.is_dir() else path.with_suffix(".py")


def _module_level_imports(module: str) -> tuple[set[str], set[str]]:
    """What importing ``module`` runs: (package modules, with their parent packages; other top-level names).

    Only the statements at module level count: imports in functions are paid when called (and there the
    package says what to install), those under ``if TYPE_CHECKING`` or ``try`` never fail the import.
    """
    ours, theirs = set(), set()
    for node in ast.parse(_source(module).read_text()).body:
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
        for name in names:
            if name.split(".")[0] != "dlfd_lightning":
                theirs.add(name.split(".")[0])
            elif _source(name).exists():
                parts = name.split(".")
                ours |= {".".join(parts[:k]) for k in range(1, len(parts) + 1)}
    return ours, theirs


def test_the_runtime_ships_every_module_its_entry_points_import_and_none_imports_torch() -> None:
    shipped = set(RUNTIME["tool"]["setuptools"]["packages"])
    seen: set[str] = set()
    todo = [".".join(m.split(".")[:k]) for m in RUNTIME_ENTRY_POINTS for k in range(1, m.count(".") + 2)]
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        package = module if _source(module).name == "__init__.py" else module.rpartition(".")[0]
        assert package in shipped, f"{module} is imported by the runtime but {package} is not in runtime/pyproject"
        ours, theirs = _module_level_imports(module)
        assert not theirs & TRAINING_MODULES, f"{module} imports {sorted(theirs & TRAINING_MODULES)} at module level"
        todo += ours
    assert "dlfd_lightning.data.dlfd.reader" in seen  # the walk reaches through the policy's readers


def _run_without_training_modules(code: str) -> subprocess.CompletedProcess[str]:
    prelude = BLOCK.format(blocked=sorted(TRAINING_MODULES))
    return subprocess.run([sys.executable, "-c", prelude + code], capture_output=True, text=True, cwd=REPO)


def test_without_torch_the_policy_imports_and_a_training_command_answers_in_one_line() -> None:
    done = _run_without_training_modules(
        "from dlfd_lightning import OnnxPolicy, Measurement; from dlfd_lightning.main import main; main(['fit'])"
    )
    assert done.returncode == 2, done.stderr
    assert re.fullmatch(
        r"error: python -m dlfd_lightning fit needs the training package \(this install lacks (torch|lightning)\): "
        r"pip install dlfd-lightning",
        done.stderr.strip(),
    ), done.stderr


def test_without_scipy_a_recorded_trial_names_the_replay_extra(tiny_root: Path) -> None:
    done = _run_without_training_modules(
        f"from dlfd_lightning.data.dlfd.reader import read_trial; read_trial({str(tiny_root)!r}, 1, ['p1_left'])"
    )
    assert done.returncode == 1
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("dlfd_lightning.core.optional.MissingDependency: reading ")
    assert "Data.mat needs scipy" in last
    assert "pip install 'dlfd-lightning-runtime[replay]'" in last
