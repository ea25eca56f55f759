"""The package's layers, lowest first, and the import graph they are checked against.

The one list of the architecture: ``tests/test_layers.py`` fails on an import that reaches up a layer or closes
a cycle (module-level imports and those inside functions alike), and ``docs/make_architecture.py`` draws the
same list and graph into ``docs/architecture.md`` and ``docs/architecture.png``. A module may import from its
own layer and every layer below it, never from above.

    python -m dlfd_lightning.core.layers    # every upward import and cycle, or "ok"
"""

from __future__ import annotations

import ast
from collections.abc import Collection, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

PACKAGE: Final = "dlfd_lightning"


@dataclass(frozen=True)
class Layer:
    """One floor of the package: the modules it holds and what it owns."""

    name: str
    """Its name, as in the docs."""
    modules: tuple[str, ...]
    """The subpackages or modules it holds, relative to the package (``core``, ``main``)."""
    owns: str
    """What it owns, one paragraph."""
    rooms: Mapping[str, str] = field(default_factory=dict)
    """Its subpackages, one job each (``cv``: what it does); its other modules are what the jobs share."""


LAYERS: Final = (
    Layer(
        "core",
        ("core",),
        "The vocabulary every other layer speaks: the batch keys and pose layout (`constants`), the names of a "
        "metric at a horizon step (`metric_names`), the two errors a user sees (`DatasetError`, "
        "`CheckpointError`), atomic file writes, the `DataSpec` that is all a model learns of its data, what one "
        "process may do alone in a multi-process run, lazy exports, the errors that name where the module names "
        "of 0.x went (`moved`), and this list of layers. It imports nothing of the package and no torch.",
    ),
    Layer(
        "optim",
        ("optim",),
        "The extended Kalman filter as a `torch.optim.Optimizer` (KF-RMLP's trainer) and its settings. It "
        "knows tensors and closures, not poses or tasks.",
    ),
    Layer(
        "models",
        ("models",),
        "The networks: the paper's F-CNN and the Table-1 backbones, the per-view encoder, the AUG fusion, the "
        "CAG heads, the self-recurrent MLP, the batched Jacobian, the normaliser whose statistics travel in the "
        "checkpoint, frame augmentation. `nn.Module`s of tensors in, tensors out.",
    ),
    Layer(
        "evaluation",
        ("evaluation",),
        "How a prediction is judged: the paper's metrics (MAE, AE, MSE, E>0.01) and the position and rotation "
        "errors by horizon step and by trial, the three trivial baselines, confidence bands with their coverage "
        "and calibration, the deferral and the trial-record gate toward a baseline, the online adaptation of the "
        "correction and the online rule a model ships with (both on whole trials and one sample at a time), "
        "out-of-fold figures with their paired bootstrap interval over trials, the text tables and the PNG plots.",
    ),
    Layer(
        "data",
        ("data",),
        "Data on disk and in windows: the formats in their rooms, and beside them one interface to both "
        "formats (`sources.py`), the robot state and the poses, the keyed frame and feature caches, the "
        "leakage-free windows, the training-trial statistics, the bootstrap by trial and the resumable sampler. "
        "It never imports models: the feature cache gets its encoder as a function.",
        {
            "dlfd": "the d-lfd release: its layout and checks, the sync rule, the reader of a trial",
            "lerobot": "LeRobotDataset: its layout, the reader (v3.0, v2.1) as trials, the writer (v3.0)",
            "synthetic": "the synthetic needle-insertion generator (rig, scene, motion) in the d-lfd layout",
        },
    ),
    Layer(
        "io",
        ("io",),
        "Files in and out: the checkpoint format and its checks, weights files read without unpickling, the "
        "frozen encoder of a checkpoint, the converter of old formats, and the model zoo (its registry, read "
        "from each entry's `entry.json` without torch, the cards rendered from those files, the store that "
        "verifies and reads the weights, and the loader that builds an entry's task by its recorded class name).",
    ),
    Layer(
        "datamodules",
        ("datamodules",),
        "The `LightningDataModule`: a split by trial, the caches built once per machine, statistics from the "
        "training trials only, the loaders, and the `DataSpec` a task is built for.",
    ),
    Layer(
        "tasks",
        ("tasks",),
        "The `LightningModule`s: the thin `PoseTask` base of hooks and its parts (checkpoint compatibility, "
        "augmentation, scoring and the reports of a stage), the CNN regression, recurrent, KF-RMLP "
        "(manual optimisation with the EKF) and ensemble tasks.",
    ),
    Layer(
        "training",
        ("training",),
        "Training runs: the LightningCLI of `fit`, `validate`, `test` and `predict`, its callbacks, "
        "ensembles trained member by member and resumed, a loader's windows predicted whole, and the shipped "
        "predictor's report (the model with the online rule its fit chose).",
    ),
    Layer(
        "apps",
        ("apps",),
        "What is built on trained models, a room a job, and the run folders and tables they share (`runs.py`).",
        {
            "benchmark": "the paper's tables: every row of a config trained and tested under one protocol",
            "cv": "cross-validation by trial (shuffled or forward in time): folds, fits, the out-of-fold report",
            "deploy": "the streaming policies (torch; onnxruntime without torch: `stream`, `onnx_policy`) and "
            "the ONNX export",
            "lerobot": "a d-lfd folder exported as a LeRobotDataset v3.0",
            "transfer": "a model on new camera views: zero-shot, fine-tuned on k trials, from scratch",
        },
    ),
    Layer(
        "commands",
        ("commands",),
        "The package's own subcommands of `python -m dlfd_lightning`, one module each: its argument parser "
        "and its call into the layers below.",
    ),
    Layer(
        "entry",
        ("__init__", "__main__", "main"),
        "The front door: the package's public names (imported on first use) and `main`, which only dispatches "
        "a subcommand.",
    ),
)
"""Every layer, lowest first."""


def module_name(path: Path, root: Path) -> str:
    """``dlfd_lightning/io/zoo.py`` -> ``dlfd_lightning.io.zoo`` (a package's ``__init__`` -> the package)."""
    return ".".join(path.relative_to(root.parent).with_suffix("").parts).removesuffix(".__init__")


def imported_modules(tree: ast.AST, modules: Collection[str]) -> Iterator[str]:
    """Every module of ``modules`` an AST imports, wherever the import stands (in a function, under TYPE_CHECKING).

    ``from dlfd_lightning.io import zoo`` imports the module ``dlfd_lightning.io.zoo`` (and the package ``io``
    only as every submodule does: that is not counted, or each package would form a cycle with its modules).
    """
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == PACKAGE:
            for alias in node.names:
                submodule = f"{node.module}.{alias.name}"
                yield submodule if submodule in modules else node.module
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name in modules)


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the package modules it imports."""
    sources = {module_name(p, root): p for p in sorted(root.rglob("*.py"))}
    return {
        name: {m for m in imported_modules(ast.parse(path.read_text()), sources) if m in sources and m != name}
        for name, path in sources.items()
    }


def layer_of(module: str) -> int:
    """The index in :data:`LAYERS` of a package module.

    Raises:
        ValueError: For a module no layer holds.
    """
    rest = module.removeprefix(PACKAGE).removeprefix(".") or "__init__"
    for index, layer in enumerate(LAYERS):
        if rest.split(".")[0] in layer.modules:
            return index
    raise ValueError(f"{module} is in no layer of dlfd_lightning.core.layers.LAYERS")


def rooms_on_disk(root: Path, layer: Layer) -> set[str]:
    """The subpackages (folders with an ``__init__.py``) of a one-folder layer."""
    folder = root / layer.modules[0]
    return {p.parent.name for p in folder.glob("*/__init__.py")}


def upward_imports(graph: Mapping[str, set[str]]) -> list[str]:
    """Every import of a module from a layer above its own, as ``a (layer) -> b (layer)``."""
    return [
        f"{module} ({LAYERS[layer_of(module)].name}) -> {target} ({LAYERS[layer_of(target)].name})"
        for module in sorted(graph)
        for target in sorted(graph[module])
        if layer_of(target) > layer_of(module)
    ]


def cycles(graph: Mapping[str, set[str]]) -> list[str]:
    """One path of each import cycle found by a depth-first walk, as ``a -> b -> a``."""
    found: list[str] = []
    done: set[str] = set()

    def visit(module: str, path: tuple[str, ...]) -> None:
        if module in path:
            found.append(" -> ".join((*path[path.index(module) :], module)))
            return
        if module in done:
            return
        for target in sorted(graph.get(module, ())):
            visit(target, (*path, module))
        done.add(module)

    for module in sorted(graph):
        visit(module, ())
    return found


def layer_graph(graph: Mapping[str, set[str]]) -> dict[str, dict[str, int]]:
    """Layer -> {layer it imports: number of module imports}, between different layers."""
    edges: dict[str, dict[str, int]] = {layer.name: {} for layer in LAYERS}
    for module, targets in graph.items():
        for target in targets:
            a, b = LAYERS[layer_of(module)].name, LAYERS[layer_of(target)].name
            if a != b:
                edges[a][b] = edges[a].get(b, 0) + 1
    return edges


def package_root() -> Path:
    """The folder of the installed package's sources."""
    return Path(__file__).resolve().parents[1]


if __name__ == "__main__":
    problems = [*upward_imports(import_graph(package_root())), *cycles(import_graph(package_root()))]
    print("\n".join(problems) or "ok")
    raise SystemExit(1 if problems else 0)
