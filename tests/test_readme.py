"""The README's Python blocks run as written, in order, from an empty folder (as on a fresh clone)."""

from __future__ import annotations

import functools
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import pytest

from dlfd_lightning.data.dlfd.reader import available_trials

REPO = Path(__file__).resolve().parents[1]


def python_blocks() -> list[str]:
    """Every fenced ``python`` block of README.md, in order."""
    blocks = re.findall(r"```python\n(.*?)```", (REPO / "README.md").read_text(), flags=re.S)
    assert blocks, "README.md has no python block"
    return blocks


def _run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    monkeypatch.chdir(tmp_path)  # the blocks write data/readme relative to where they run
    monkeypatch.setenv("DLFD_CACHE_DIR", str(tmp_path / "cache"))
    namespace: dict[str, Any] = {}
    for block in python_blocks():
        exec(compile(block, "README.md", "exec"), namespace)
    return namespace


def test_the_readme_python_blocks_run_in_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # the fast tier: one batch instead of the example's epoch, everything else as written
    monkeypatch.setattr(pl, "Trainer", functools.partial(pl.Trainer, fast_dev_run=True))
    namespace = _run(tmp_path, monkeypatch)
    assert namespace["model"].spec == namespace["data"].spec
    assert available_trials(tmp_path / "data" / "readme") == [1, 2, 3, 4, 5, 6]
    policy, action = namespace["policy"], namespace["action"]
    assert action.pose.shape == (policy.spec.horizon, 7)
    assert policy.spec.views == ("p1_left", "p2_left")


@pytest.mark.slow
def test_the_readme_python_blocks_run_as_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    namespace = _run(tmp_path, monkeypatch)
    assert namespace["model"].trainer.current_epoch == 1  # the example's whole epoch ran


def _written_paths() -> list[str]:
    """The folders the README's and docs' commands write into the checkout (``--out X``, the python blocks' roots)."""
    texts = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
    found = set()
    for path in texts:
        text = path.read_text()
        found |= {m for m in re.findall(r"--out[ =]([\w./-]+)", text) if m not in {"DIR", "OUT"}}
        found |= set(re.findall(r"(?:root|Path)\(?\s*=?\s*\"(data/[\w-]+)\"", text))
    return sorted(p for p in found if not p.startswith(("/", "..", "docs/")))  # docs/: figures kept on purpose


def test_what_the_readmes_commands_write_is_ignored_by_git() -> None:
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout: .gitignore cannot be asked")
    paths = _written_paths()
    assert "data/readme" in paths and any(p.startswith("export") for p in paths)  # the scan finds them
    done = subprocess.run(["git", "check-ignore", "--no-index", *paths], cwd=REPO, capture_output=True, text=True)
    assert sorted(done.stdout.split()) == paths, f"not ignored: {sorted(set(paths) - set(done.stdout.split()))}"
