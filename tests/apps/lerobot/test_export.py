"""The LeRobot commands end to end in subprocesses: ``synth --format lerobot``, ``export lerobot``, a fit on each."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import ONE_SHORT_EPOCH, QUICKSTART, cli_args, only, run_cli

from dlfd_lightning.data.dlfd.reader import read_trial
from dlfd_lightning.data.lerobot.reader import LeRobotSource


@pytest.mark.slow
def test_synth_writes_a_lerobot_dataset_that_a_fit_reads(tmp_path: Path) -> None:
    out = tmp_path / "synthetic_lerobot"
    run_cli(["synth", "--out", str(out), "--trials", "4", "--format", "lerobot", "--workers", "1"])
    assert [p.name for p in tmp_path.iterdir()] == ["synthetic_lerobot"]  # the d-lfd staging copy is gone
    source = LeRobotSource(out)
    assert source.trials() == [1, 2, 3, 4] and len(source.views()) == 6
    split = ["--data.split.train_trials=[1, 2]", "--data.split.val_trials=[3]", "--data.split.test_trials=[4]"]
    run_cli(cli_args("fit", QUICKSTART, out, tmp_path, "fit", *ONE_SHORT_EPOCH, *split))
    metrics = json.loads(only(tmp_path / "fit", "test_metrics.json").read_text())
    assert list(metrics) == ["model", "persistence", "constant_velocity", "last_command"]
    again = run_cli(["synth", "--out", str(out), "--trials", "4", "--format", "lerobot"], returncode=2)
    assert f"{out} exists; give a new folder" in again.stderr


@pytest.mark.slow
def test_export_lerobot_takes_the_trials_and_views_asked_for(tiny_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "export"
    result = run_cli(["export", "lerobot", "--root", str(tiny_root), "--out", str(out), "--views", "p2_left",
                      "--trials", "2-3,5"])  # fmt: skip
    assert f"wrote {out}" in result.stdout
    source = LeRobotSource(out)
    assert source.trials() == [2, 3, 5] and source.views() == ["p2_left"]
    np.testing.assert_array_equal(source.read(5).arm2_next, read_trial(tiny_root, 5).arm2_next)
    bad = run_cli(["export", "lerobot", "--root", str(tiny_root), "--out", str(tmp_path / "b"), "--trials", "9"], 2)
    assert "trials [9] are not in" in bad.stderr and not (tmp_path / "b").exists()
