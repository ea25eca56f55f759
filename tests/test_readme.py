"""The README's Python blocks run as written, in order, from an empty folder (as on a fresh clone)."""

from __future__ import annotations

import functools
import re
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
