"""Targets of several future commands: every task starts at its baseline, losses and metrics count only the
labels inside a trial, and the command line reports every horizon step with its plot and prediction rows."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from helpers import ONE_SHORT_EPOCH, QUICKSTART, cli_args, make_datamodule

from dlfd_lightning import CNNRegressionTask, DLfDDataModule, KFRMLPTask, RecurrentTask
from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.evaluation.baselines import BASELINES
from dlfd_lightning.evaluation.plots import plot_runs_by_horizon
from dlfd_lightning.main import main
from dlfd_lightning.tasks.base import PoseTask

H, B, N, V = 3, 5, 2, 2
FRAMES = DataSpec(window=N, image_size=(24, 32), horizon=H)
FEATURES = DataSpec(window=N, feature_dim=6, encoder_hash="abc", horizon=H)


def _batch(spec: DataSpec, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)

    def pose() -> torch.Tensor:
        p = torch.randn(B, 7, generator=g, dtype=torch.float64)
        p[:, :4] = torch.nn.functional.normalize(p[:, :4], dim=-1)
        return p

    images = (
        torch.randn(B, N, V, spec.feature_dim, generator=g)
        if spec.serves_features
        else torch.randint(0, 256, (B, N, V, 3, *spec.image_size), generator=g, dtype=torch.uint8)
    )
    mask = torch.ones(B, H, dtype=torch.bool)
    mask[-1, 1:] = False  # the last window is near its trial's end
    return {
        K.IMAGES: images,
        K.STATE: torch.randn(B, N, spec.state_dim, generator=g),
        K.CALIBRATION: torch.randn(B, V, spec.calibration_dim, generator=g),
        K.PAD_MASK: torch.zeros(B, N, dtype=torch.bool),
        K.CURRENT_POSE: pose(),
        K.PREVIOUS_POSE: pose(),
        K.LAST_COMMAND: pose(),
        K.NEXT_POSE: torch.stack([pose() for _ in range(H)], dim=1),  # (B, H, 7)
        K.TARGET_MASK: mask,
    }


def _fitted_stats(task: PoseTask) -> None:
    """Statistics far from (0, 1), so an output that is not exactly zero would show in the pose."""
    spec = task.spec
    task.normalizer.load_stats(
        {
            "state_mean": np.full(spec.state_dim, 0.3),
            "state_std": np.full(spec.state_dim, 2.0),
            "pose_mean": np.zeros(7),
            "pose_std": np.ones(7),
            "calibration_mean": np.zeros(spec.calibration_dim),
            "calibration_std": np.ones(spec.calibration_dim),
            "residual_std": np.linspace(0.5, 3.0, H * 7).reshape(H, 7),
        }
    )


TASKS = {
    "cnn": lambda residual: CNNRegressionTask(encoder={"kwargs": {"widths": [4]}}, spec=FRAMES, residual_to=residual),
    "gru": lambda residual: RecurrentTask(hidden=(6,), dense=(4,), spec=FEATURES, residual_to=residual),
    "dense": lambda residual: RecurrentTask(head="dense", dense=(4,), spec=FEATURES, residual_to=residual),
    "kf_rmlp": lambda residual: KFRMLPTask(hidden_sizes=(5,), spec=FEATURES, residual_to=residual),
}


@pytest.mark.parametrize("residual", list(BASELINES))
@pytest.mark.parametrize("kind", list(TASKS))
def test_an_untrained_model_is_its_baseline_exactly(kind: str, residual: str) -> None:
    task = TASKS[kind](residual).eval()
    _fitted_stats(task)
    batch = _batch(task.spec)
    with torch.no_grad():
        output = task(batch)  # (B, H, 7)
        pose = task.predict_pose(batch, output)
    assert output.shape == (B, H, 7) and torch.equal(output, torch.zeros_like(output))
    known = (batch[K.CURRENT_POSE], batch[K.PREVIOUS_POSE], batch[K.LAST_COMMAND])
    torch.testing.assert_close(pose, BASELINES[residual](*known, H), rtol=0, atol=1e-12)
    # the predicted poses are not the baseline's once the output moves: the zero is not hard-wired
    other = task.predict_pose(batch, torch.ones_like(output))
    assert (other[..., 4:] - pose[..., 4:]).abs().min() > 0.1


def test_an_unknown_reference_is_refused() -> None:
    with pytest.raises(ValueError, match=r"residual_to must be one of \['persistence', 'constant_velocity', 'last"):
        CNNRegressionTask(spec=FRAMES, residual_to="oracle")


def test_the_loss_counts_only_labels_inside_the_trial() -> None:
    task = TASKS["cnn"]("last_command")
    _fitted_stats(task)
    batch = _batch(task.spec)
    output = torch.randn(B, H, 7)
    loss = task.pose_loss(output, batch)
    moved = dict(batch, **{K.NEXT_POSE: batch[K.NEXT_POSE].clone()})
    moved[K.NEXT_POSE][-1, 1:] += 1e3  # labels past the end (masked) change: the loss does not
    assert float(task.pose_loss(output, moved)) == pytest.approx(float(loss), rel=1e-12)
    moved[K.NEXT_POSE][-1, 0] += 1e3  # a label that exists changes: it does
    assert float(task.pose_loss(output, moved)) > 10 * float(loss)
    expected = (output - task.target(batch))[batch[K.TARGET_MASK]].square().mean()  # the 13 existing labels
    assert float(loss) == pytest.approx(float(expected), rel=1e-6)
    task.loss_kind = "l1"
    absolute = (output - task.target(batch))[batch[K.TARGET_MASK]].abs().mean()
    assert float(task.pose_loss(output, batch)) == pytest.approx(float(absolute), rel=1e-6)
    task.loss_kind = "mse"
    for make in (CNNRegressionTask, RecurrentTask):
        with pytest.raises(ValueError, match=r"loss must be one of \['mse', 'l1'\], got 'huber'"):
            make(spec=FEATURES if make is RecurrentTask else FRAMES, loss="huber")
    constant = task.normalizer.residual_std.clone()
    constant[:, :4] = 0.0  # the orientation never varies: what the model outputs there cannot count
    task.normalizer.residual_std.copy_(constant)
    noisy = output.clone()
    noisy[..., :4] += 100.0
    assert float(task.pose_loss(noisy, batch)) == pytest.approx(float(task.pose_loss(output, batch)), rel=1e-12)
    with pytest.raises(ValueError, match=r"must return \(B, H, 7\) = \(5, 3, 7\), got \(5, 7\)"):
        task.pose_loss(output[:, 0], batch)  # would broadcast to (B, B, 7) against the target


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_fit_test_and_predict_report_every_horizon_step(tiny_root: Path, tmp_path: Path) -> None:
    horizon = ("--data.windows.horizon", "6", "--data.state.command_history", "2")
    main(cli_args("fit", QUICKSTART, tiny_root, tmp_path, "out", *ONE_SHORT_EPOCH, *horizon))
    table = json.loads(next((tmp_path / "out").rglob("test_metrics.json")).read_text())
    assert set(table) == {"model", "persistence", "constant_velocity", "last_command"}
    for row in table.values():
        assert {"pos_mm", "AE", "pos_mm@5", "MAE@5", "pos_mm@6"} <= set(row) and "pos_mm@2" not in row
    # every baseline fades with the horizon
    for name in ("persistence", "constant_velocity", "last_command"):
        assert table[name]["pos_mm"] < table[name]["pos_mm@5"] < table[name]["pos_mm@6"], name
    png = next((tmp_path / "out").rglob("test_error_by_horizon.png"))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    by_step = next((tmp_path / "out").rglob("test_metrics_by_step.json"))
    steps = json.loads(by_step.read_text())
    assert set(steps) == set(table) and len(steps["model"]["pos_mm"]) == 6
    for name in table:  # the reported steps are the curves' values
        assert steps[name]["pos_mm"][4] == pytest.approx(table[name]["pos_mm@5"], rel=1e-12)
    # each test trial's errors: they pool (weighted by its labels) to the table's, for every predictor and step
    by_trial = json.loads(by_step.with_name("test_metrics_by_trial.json").read_text())
    data = DLfDDataModule.from_config(yaml.safe_load(next((tmp_path / "out").rglob("config.yaml")).read_text())["data"])
    data.setup("test")
    assert sorted(map(int, by_trial)) == sorted(data.splits["test"])
    for name in table:
        for step in range(6):
            counts = [trial["windows"][step] for trial in by_trial.values()]
            pooled = sum(t[name][step] * n for t, n in zip(by_trial.values(), counts, strict=True)) / sum(counts)
            assert pooled == pytest.approx(steps[name]["pos_mm"][step], rel=1e-9), (name, step)
    assert len({round(t["model"][0], 9) for t in by_trial.values()}) == len(by_trial)  # not one figure copied
    png = by_step.with_name("test_error_by_trial.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    both = tmp_path / "both.png"
    main(["plot", "--out", str(both), f"model={by_step}", f"again={by_step}"])
    assert both.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(DatasetError, match=r"table\.json: not a <stage>_metrics_by_step\.json"):
        plot_runs_by_horizon({"x": next((tmp_path / "out").rglob("test_metrics.json")).with_name("table.json")}, both)
    ckpt = next((tmp_path / "out").rglob("last.ckpt"))
    assert torch.load(ckpt, weights_only=True)["hyper_parameters"]["spec"]["horizon"] == 6

    out = tmp_path / "pred.csv"
    callback = "dlfd_lightning.training.callbacks.PredictionWriter"
    writer = (f"--trainer.callbacks+={callback}", f"--trainer.callbacks.path={out}")
    main(cli_args("predict", QUICKSTART, tiny_root, tmp_path, "pred", *horizon, "--ckpt_path", str(ckpt), *writer))
    rows = list(csv.DictReader(out.open()))
    windows = {(r["trial"], r["t"]) for r in rows}
    assert len(rows) == 6 * len(windows)  # one row per window and horizon step
    assert [r["step"] for r in rows[:6]] == ["1", "2", "3", "4", "5", "6"]


@pytest.mark.parametrize("residual", list(BASELINES))
def test_the_baselines_loss_on_the_training_trials_is_one(tiny_root: Path, tmp_path: Path, residual: str) -> None:
    dm = make_datamodule(
        root=str(tiny_root), image_size=(24, 32), horizon=4, cache_dir=str(tmp_path / "cache"), cache_workers=0
    )
    dm.prepare_data()
    dm.setup("fit")
    task = CNNRegressionTask(encoder={"kwargs": {"widths": [4]}}, spec=dm.spec, residual_to=residual)
    task.normalizer.load_stats(dm.statistics(residual))
    train = dm.datasets["train"]
    batch = train.__getitems__(list(range(len(train))))  # every training window
    zero = torch.zeros(len(train), 4, 7)  # what the untrained model outputs: the baseline itself
    # per step and element the target is divided by its training rms, so the mean square over them is 1
    assert float(task.pose_loss(zero, batch)) == pytest.approx(1.0, rel=1e-6)
    val = dm.datasets["val"].__getitems__(list(range(len(dm.datasets["val"]))))
    assert float(task.pose_loss(torch.zeros(len(dm.datasets["val"]), 4, 7), val)) != pytest.approx(1.0, rel=1e-3)
