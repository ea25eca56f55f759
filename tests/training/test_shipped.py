"""Ship what is evaluated: ``fit --online`` chooses the rule on validation, keeps it, and every reader applies it."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
import yaml
from helpers import ONE_SHORT_EPOCH, QUICKSTART, cli_args

from dlfd_lightning.core import constants as K
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.io.checkpoints import load_task
from dlfd_lightning.main import main
from dlfd_lightning.tasks.base import PoseTask
from dlfd_lightning.training.predicting import predict_loader

SHORT = ("--data.windows.window", "3", "--data.windows.horizon", "2", *ONE_SHORT_EPOCH)


@pytest.fixture(scope="module")
def shipped_fit(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A short quickstart fit that ships the rule adapt_gate. Returns (its calibrated checkpoint, work dir)."""
    work = tmp_path_factory.mktemp("shipped")
    main(
        cli_args(
            "fit", QUICKSTART, tiny_root, work, "fit", *SHORT, "--test_after_fit", "true", "--online", "adapt_gate"
        )
    )
    return next((work / "fit").rglob("*-calibrated.ckpt")), work


def _test_predictions(task: PoseTask, work: Path) -> Any:
    """The raw model's predictions of every test window, on the data of the fit's own saved config."""
    config = yaml.safe_load(next((work / "fit").rglob("config.yaml")).read_text())
    dm = DLfDDataModule.from_config(config["data"])
    dm.prepare_data()
    dm.setup("test")
    return predict_loader(task, dm.test_dataloader())


@pytest.mark.slow  # end to end: a fit through the CLI
def test_fit_keeps_the_rule_and_reports_the_shipped_predictor(shipped_fit: tuple[Path, Path], tiny_root: Path) -> None:
    ckpt, work = shipped_fit
    task = cast(PoseTask, load_task(ckpt))
    rule = task.online_rule()
    assert rule.kind == "adapt_gate" and rule.gate is not None and rule.adaptation is not None
    log_dir = (
        ckpt.parents[1]
        if (ckpt.parents[1] / "test_shipped.json").is_file()
        else next(p.parent for p in (work / "fit").rglob("test_shipped.json"))
    )
    table = json.loads((log_dir / "test_shipped.json").read_text())
    assert table["rule"] == rule.as_dict()
    # the shipped row is the checkpoint's rule applied to the raw model's test windows
    pred = _test_predictions(task, work)
    pred = pred.with_pose("shipped", rule.apply(pred))
    shipped = pred.poses["shipped"][..., 4:] - pred.true[..., 4:]
    error = np.where(pred.mask, np.linalg.norm(shipped, axis=-1), 0.0)
    expected = error[:, 0].sum() / pred.mask[:, 0].sum()
    assert table["pooled"]["shipped"]["step 1"]["error_mm"] == pytest.approx(expected, rel=1e-9)
    assert set(table["pooled"]) == {"model", "shipped", "last_command", "constant_velocity", "persistence"}
    assert set(table["by_trial"]) == {str(t) for t in np.unique(pred.trial)}
    assert (log_dir / "val_shipped.json").is_file()


@pytest.mark.slow  # end to end: a fit and a predict through the CLI
def test_predict_writes_the_shipped_poses(shipped_fit: tuple[Path, Path], tiny_root: Path, tmp_path: Path) -> None:
    ckpt, work = shipped_fit
    main(cli_args("predict", QUICKSTART, tiny_root, work, "pred", *SHORT, "--ckpt_path", str(ckpt)))
    written = next((work / "pred").rglob("predictions.csv"))
    with written.open(newline="") as file:
        rows = list(csv.DictReader(file))
    task = cast(PoseTask, load_task(ckpt))
    pred = _test_predictions(task, work)
    shipped = task.online_rule().apply(pred)  # (N, H, 7)
    order = {(int(t), int(s)): i for i, (t, s) in enumerate(zip(pred.trial, pred.t, strict=True))}
    got = np.array([[float(r[n]) for n in K.POSE_NAMES] for r in rows])
    want = np.array([shipped[order[int(r["trial"]), int(r["t"])], int(r["step"]) - 1] for r in rows])
    np.testing.assert_allclose(got, want, atol=1e-9)
    raw = np.array([pred.poses["model"][order[int(r["trial"]), int(r["t"])], int(r["step"]) - 1] for r in rows])
    assert np.abs(got - raw).max() > 1e-9  # the rule acts here: the file is not the raw model's


def test_an_unknown_rule_is_refused_before_training(
    tiny_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit):
        main(
            cli_args(
                "fit", QUICKSTART, tiny_root, tmp_path, "x", *SHORT, "--test_after_fit", "true", "--online", "gates"
            )
        )
    assert "--online 'gates': give one of none, gate, adapt, adapt_gate" in capsys.readouterr().err
    assert not list(tmp_path.rglob("*.ckpt"))  # refused before anything was trained


@pytest.mark.slow  # end to end: a fit through the CLI
def test_a_model_to_deploy_trains_and_validates_on_every_trial(tiny_root: Path, tmp_path: Path) -> None:
    """``test_trials: []`` is a split of its own: train and validate on every trial, no test table."""
    split = ("--data.split.train_trials", "[1, 2, 3, 4]", "--data.split.val_trials", "[5, 6]")
    split += ("--data.split.test_trials", "[]")
    main(cli_args("fit", QUICKSTART, tiny_root, tmp_path, "deploy", *SHORT, *split, "--test_after_fit", "true",
                  "--online", "gate"))  # fmt: skip
    ckpt = next((tmp_path / "deploy").rglob("*-calibrated.ckpt"))
    assert cast(PoseTask, load_task(ckpt)).online_rule().kind == "gate"
    assert next((tmp_path / "deploy").rglob("val_shipped.json"))
    assert not list((tmp_path / "deploy").rglob("test_metrics.json"))
    with pytest.raises(SystemExit):  # any other empty split is still refused
        main(cli_args("fit", QUICKSTART, tiny_root, tmp_path, "x", *SHORT, "--data.split.train_trials", "[1, 2]",
                      "--data.split.val_trials", "[]", "--data.split.test_trials", "[3]"))  # fmt: skip
