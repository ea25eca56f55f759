"""Mutation testing of the core modules: the share of small code changes (mutants) that the tests catch.

For each core module, mutmut changes the code one mutation at a time (an operator, a constant, a comparison,
a removed call) and runs only that module's test files; a mutant the tests do not fail on "survives" and
points at behaviour no test pins. Each module runs in a fresh copy of the tracked files, so the working tree
is never touched. Not part of the test suite: it takes minutes per module on 2 cores.

    pip install -e ".[dev,mutation]"
    python tests/mutation.py                         # every core module
    python tests/mutation.py dlfd_lightning/evaluation/metrics.py   # one of them

Prints, per module, the mutants, how many the tests killed (failed or timed out on), how many survived,
and the kill rate; then the surviving mutants' names (``mutmut show NAME`` in the printed folder shows one).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# module -> the pytest arguments that select the tests owning its behaviour (fast ones: each mutant runs them)
CORE: dict[str, tuple[str, ...]] = {
    "dlfd_lightning/evaluation/metrics.py": ("tests/evaluation/test_metrics.py", "tests/evaluation/test_wiring.py"),
    "dlfd_lightning/evaluation/baselines.py": ("tests/evaluation/test_metrics.py", "tests/evaluation/test_wiring.py"),
    "dlfd_lightning/data/windows.py": ("tests/data/test_windows.py",),
    "dlfd_lightning/data/stats.py": ("tests/evaluation/test_metrics.py",),
    # the filter's own tests; its run through Lightning's Trainer belongs to the task, and costs 2 s a mutant
    "dlfd_lightning/optim/ekf.py": (
        "tests/optim/test_ekf.py",
        "tests/optim/test_ekf_contract.py",
        "-k",
        "not lightning_manual_optimisation",
    ),
    "dlfd_lightning/optim/settings.py": ("tests/optim/test_ekf_contract.py", "tests/optim/test_settings.py"),
    "dlfd_lightning/optim/blocks.py": ("tests/optim/test_ekf.py", "tests/optim/test_ekf_contract.py"),
    "dlfd_lightning/optim/update.py": ("tests/optim/test_ekf.py", "tests/optim/test_ekf_contract.py"),
    "dlfd_lightning/data/dlfd/reader.py": ("tests/data/dlfd/test_reader.py",),
    "dlfd_lightning/data/dlfd/layout.py": ("tests/data/dlfd/test_reader.py",),
    "dlfd_lightning/data/dlfd/sync.py": ("tests/data/dlfd/test_reader.py",),
    "dlfd_lightning/data/poses.py": ("tests/data/dlfd/test_reader.py",),
    "dlfd_lightning/evaluation/bands.py": ("tests/evaluation/test_bands.py",),
    "dlfd_lightning/data/bagging.py": ("tests/data/test_bagging.py",),
}
GOAL = 0.9


def tracked_copy(target: Path) -> None:
    """Copy the files git tracks (and untracked, unignored ones) into ``target``."""
    listed = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    for name in listed:
        source = REPO / name
        if source.is_file():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target / name)


def configure(copy: Path, module: str, tests: tuple[str, ...]) -> None:
    """Point mutmut at one module and its tests in the copy's pyproject.toml.

    The whole package is copied into mutmut's folder (a lone module would shadow its package without its
    siblings); every other file of it is excluded from mutation.
    """
    others = sorted(str(p.relative_to(copy)) for p in (copy / "dlfd_lightning").rglob("*.py") if p != copy / module)
    pyproject = copy / "pyproject.toml"
    config = (
        "\n[tool.mutmut]\n"
        'source_paths = ["dlfd_lightning"]\n'
        f"do_not_mutate = {others!r}\n"
        f"pytest_add_cli_args_test_selection = {list(tests)!r}\n"
        'also_copy = ["configs", "tests", "pyproject.toml"]\n'
    ).replace("'", '"')
    pyproject.write_text(pyproject.read_text() + config)


def run_module(module: str, tests: tuple[str, ...], keep: Path) -> dict[str, object]:
    """Mutate one module in a fresh copy; returns mutmut's counts and the survivors' names."""
    copy = keep / Path(module).stem
    if copy.exists():
        shutil.rmtree(copy)
    copy.mkdir(parents=True)
    tracked_copy(copy)
    configure(copy, module, tests)
    # one thread per test process: mutmut forks a process per mutant, and torch's OpenMP pool spins in a
    # forked child until mutmut's CPU limit kills it (every EKF mutant ended in SIGXCPU that way)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-m", "mutmut", "run"], cwd=copy, check=False, capture_output=True, env=env)
    subprocess.run([sys.executable, "-m", "mutmut", "export-cicd-stats"], cwd=copy, check=True, capture_output=True)
    stats = json.loads((copy / "mutants" / "mutmut-cicd-stats.json").read_text())
    listing = subprocess.run(
        [sys.executable, "-m", "mutmut", "results"], cwd=copy, capture_output=True, text=True, check=True
    ).stdout
    stats["survivors"] = [line.split(":")[0].strip() for line in listing.splitlines() if "survived" in line]
    stats["folder"] = str(copy)
    return stats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("modules", nargs="*", default=list(CORE), help="modules to mutate (default: all core)")
    parser.add_argument("--keep", type=Path, default=None, help="folder for the copies (default: a temporary one)")
    args = parser.parse_args()
    unknown = [m for m in args.modules if m not in CORE]
    if unknown:
        parser.error(f"not a core module: {unknown}; choose from {list(CORE)}")
    keep = args.keep or Path(tempfile.mkdtemp(prefix="dlfd-mutation-"))
    rows = []
    for module in args.modules:
        print(f"mutating {module} against {' '.join(CORE[module])} ...", flush=True)
        rows.append((module, run_module(module, CORE[module], keep)))
    print(f"\n{'module':<34}{'mutants':>8}{'killed':>8}{'timeout':>8}{'survived':>9}{'no test':>8}{'kill rate':>10}")
    for module, s in rows:
        total = int(s["total"]) - int(s["skipped"])  # type: ignore[call-overload]  # a mutant no test runs counts
        caught = int(s["killed"]) + int(s["timeout"]) + int(s["segfault"])  # type: ignore[call-overload]
        rate = caught / total if total else float("nan")
        mark = "" if rate >= GOAL else f"  (goal {GOAL:.0%})"
        counts = f"{s['total']:>8}{s['killed']:>8}{s['timeout']:>8}{s['survived']:>9}{s['no_tests']:>8}"
        print(f"{module:<34}{counts}{rate:>10.1%}{mark}")
    for module, s in rows:
        if s["survivors"]:
            print(f"\nsurvivors of {module} (in {s['folder']}):")
            for name in s["survivors"]:  # type: ignore[attr-defined]
                print(f"  {name}")


if __name__ == "__main__":
    main()
