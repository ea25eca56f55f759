"""Wiring tests: a task's metrics and baselines against a direct computation, the metric's reduction across
processes and the reader's rotation check (fast: the mutation runs of metrics.py and baselines.py use them)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.data.dlfd.reader import pose_from_matrices
from dlfd_lightning.evaluation.metrics import PoseErrors
from dlfd_lightning.tasks.regression import CNNRegressionTask

# label statistics far from (0, 1), so a metric computed in raw units instead of z-units shows
POSE_MEAN = np.array([0.1, -0.2, 0.3, 0.9, 40.0, -25.0, 60.0])
POSE_STD = np.array([0.5, 0.5, 0.5, 0.5, 2.0, 4.0, 8.0])


def _task() -> CNNRegressionTask:
    task = CNNRegressionTask(encoder={"backbone": "fcnn", "kwargs": {"widths": [4]}}, spec=DataSpec())
    stats = {"residual_std": np.ones((1, 7)), "pose_mean": POSE_MEAN, "pose_std": POSE_STD}
    stats.update(state_mean=np.zeros(13), state_std=np.ones(13), calibration_mean=np.zeros(24))
    stats.update(calibration_std=np.ones(24))
    task.normalizer.load_stats(stats)
    return task


def _poses(rng: np.random.Generator, b: int) -> torch.Tensor:
    quat = rng.normal(size=(b, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return torch.from_numpy(np.concatenate([quat, rng.normal(size=(b, 3)) * 5 + POSE_MEAN[4:]], axis=1))


def _z(pose: np.ndarray) -> np.ndarray:
    return (pose - POSE_MEAN) / POSE_STD


def _plus_last_step(start: np.ndarray, current: np.ndarray, previous: np.ndarray) -> np.ndarray:
    pose = start + current - previous
    pose[:, :4] /= np.linalg.norm(pose[:, :4], axis=1, keepdims=True)
    return pose


def test_task_scores_model_and_baselines_in_label_z_units_over_every_batch() -> None:
    rng = np.random.default_rng(0)
    task = _task()
    batches, preds = [], []
    for b in (5, 7):
        keys = (K.CURRENT_POSE, K.PREVIOUS_POSE, K.LAST_COMMAND, K.NEXT_POSE)
        batches.append({key: _poses(rng, b) for key in keys})
        batches[-1][K.TRIAL] = torch.from_numpy(rng.integers(1, 4, size=b))  # (B,) windows of trials 1-3
        preds.append(batches[-1][K.NEXT_POSE] + torch.from_numpy(rng.normal(size=(b, 7)) * 0.01))
    preds[0][0, 5] += 3.0  # the largest model error of all lies in the FIRST batch
    for batch, pred in zip(batches, preds, strict=True):
        batch[K.NEXT_POSE] = batch[K.NEXT_POSE][:, None]  # (B, 1, 7): a horizon of one step
        batch[K.TARGET_MASK] = torch.ones(len(pred), 1, dtype=torch.bool)
        task.update_metrics("test", batch, pred[:, None])

    cat = {key: np.concatenate([b[key].numpy() for b in batches]) for key in batches[0]}
    cat[K.NEXT_POSE] = cat[K.NEXT_POSE][:, 0]
    current, previous = cat[K.CURRENT_POSE], cat[K.PREVIOUS_POSE]
    expected_pose = {
        "model": np.concatenate([p.numpy() for p in preds]),
        "persistence": current,
        "constant_velocity": _plus_last_step(current, current, previous),
        "last_command": _plus_last_step(cat[K.LAST_COMMAND], current, previous),
    }
    assert set(expected_pose) == set(task.scores.metrics["test"])  # type: ignore[arg-type]  # every predictor checked
    for name, pose in expected_pose.items():
        err = np.abs(_z(pose) - _z(cat[K.NEXT_POSE]))  # (S, 7) in label z-units
        got = {k: float(v) for k, v in task.scores.metric("test", name).compute().items()}
        assert got["MAE"] == pytest.approx(err.max(), rel=1e-9), name
        assert got["AE"] == pytest.approx(err.mean(), rel=1e-9), name
        assert got["MSE"] == pytest.approx((err**2).mean(), rel=1e-9), name
        assert got["E>0.01"] == pytest.approx(100 * (err > 0.01).mean(), rel=1e-9), name
        mm = np.linalg.norm(pose[:, 4:] - cat[K.NEXT_POSE][:, 4:], axis=1)  # (S,)
        assert got["pos_mm"] == pytest.approx(mm.mean(), rel=1e-9), name
        by_trial = task.scores.trial_errors["test"].compute()
        assert sorted(by_trial) == sorted(set(cat[K.TRIAL].tolist())), name
        for trial, row in by_trial.items():  # each trial's mean over its own windows, in both batches
            assert row["windows"] == [float((cat[K.TRIAL] == trial).sum())]
            assert row[name][0] == pytest.approx(mm[cat[K.TRIAL] == trial].mean(), rel=1e-9), (name, trial)


def test_the_largest_error_survives_the_merge_of_two_processes_states() -> None:
    # what DDP's reduction does to the states of two ranks: MAE must be the max of both, the rest sums
    def metric(errors: list[float]) -> PoseErrors:
        m = PoseErrors()
        e = torch.tensor(errors, dtype=torch.float64)[:, None, None].expand(-1, 1, 7)  # (B, 1, 7)
        pose = torch.zeros(len(errors), 1, 7, dtype=torch.float64)
        pose[..., 3] = 1
        m.update(e, torch.zeros_like(e), pose, pose, torch.ones(len(errors), 1, dtype=torch.bool))
        return m

    rank0, rank1 = metric([0.5, 0.1]), metric([0.3, 0.2, 0.2])
    rank0.merge_state(rank1)
    out = rank0.compute()
    assert float(out["MAE"]) == pytest.approx(0.5)
    assert float(out["AE"]) == pytest.approx((0.5 + 0.1 + 0.3 + 0.2 + 0.2) / 5)
    assert float(out["E>0.01"]) == pytest.approx(100.0)


def test_a_reflection_is_not_a_rotation() -> None:
    matrices = np.tile(np.eye(4), (3, 1, 1))
    matrices[1, :3, :3] = np.diag([1.0, 1.0, -1.0])  # orthonormal, det -1: a mirror, not a pose
    with pytest.raises(DatasetError, match=r"Data\.mat: field d of sample 2 is not a rotation .*det = -1"):
        pose_from_matrices(matrices, "Data.mat", "d")
    matrices[1, :3, :3] = np.eye(3)
    assert pose_from_matrices(matrices).shape == (3, 7)
