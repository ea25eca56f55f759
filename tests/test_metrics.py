from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dlfd_lightning.baselines import constant_velocity, persistence
from dlfd_lightning.data.stats import fit_stats
from dlfd_lightning.data.windows import TrialSequence
from dlfd_lightning.metrics import PoseErrors, rotation_error_deg
from dlfd_lightning.models.normalizer import Normalizer


def test_metrics_match_a_direct_computation() -> None:
    rng = np.random.default_rng(0)
    pred_z, true_z = rng.normal(size=(2, 50, 7)) * 0.02
    pose = np.tile([0, 0, 0, 1, 0, 0, 0], (50, 1)).astype(float)
    moved = pose.copy()
    moved[:, 4] += 3.0  # 3 mm off in x
    metric = PoseErrors()
    for half in (slice(0, 20), slice(20, 50)):  # two batches accumulate like one
        metric.update(
            torch.tensor(pred_z[half]), torch.tensor(true_z[half]), torch.tensor(moved[half]), torch.tensor(pose[half])
        )
    out = metric.compute()
    err = np.abs(pred_z - true_z)
    assert float(out["MAE"]) == pytest.approx(err.max())
    assert float(out["AE"]) == pytest.approx(err.mean())
    assert float(out["MSE"]) == pytest.approx((err**2).mean())
    assert float(out["E>0.01"]) == pytest.approx(100 * (err > 0.01).mean())
    assert float(out["pos_mm"]) == pytest.approx(3.0)
    assert float(out["rot_deg"]) == pytest.approx(0.0, abs=1e-6)


def test_rotation_error_is_the_relative_angle_and_sign_invariant() -> None:
    q1 = Rotation.from_euler("z", 10, degrees=True).as_quat()
    q2 = Rotation.from_euler("z", 40, degrees=True).as_quat()
    angle = rotation_error_deg(torch.from_numpy(q1[None]), torch.from_numpy(-q2[None]))  # (1, 4) each
    assert float(angle) == pytest.approx(30.0, abs=1e-6)


def test_baselines() -> None:
    prev = torch.tensor([[0.0, 0, 0, 1, 1, 2, 3]], dtype=torch.float64)
    cur = torch.tensor([[0.0, 0, 0, 1, 1.5, 2, 2]], dtype=torch.float64)
    assert torch.equal(persistence(cur, prev), cur)
    cv = constant_velocity(cur, prev)
    assert cv[0, 4:].tolist() == [2.0, 2.0, 1.0] and cv[0, 3] == 1.0
    assert torch.equal(constant_velocity(cur, cur), cur)  # first sample: no step to repeat


def _seq(n: int, shift: float) -> TrialSequence:
    pose = np.tile([0, 0, 0, 1, 0, 0, 0], (n, 1)).astype(float)
    pose[:, 4] = shift + np.arange(n) * 0.04
    nxt = pose.copy()
    nxt[:, 4] += 0.04
    state = np.concatenate([pose, np.zeros((n, 6))], axis=1)
    return TrialSequence(1, state, pose, nxt, [np.zeros((n, 2))])


def test_normalizer_round_trips_and_keeps_constant_dims_exact() -> None:
    stats = fit_stats([_seq(10, 0.0), _seq(10, 5.0)], np.ones((2, 24)))
    assert stats["delta_std"][:4].max() == 0  # the orientation never changes
    # the delta is the command minus the pose: +0.04 mm in x at every sample
    np.testing.assert_allclose(stats["delta_mean"], [0, 0, 0, 0, 0.04, 0, 0], atol=1e-12)
    np.testing.assert_allclose(stats["delta_std"], 0.0, atol=1e-12)
    norm = Normalizer(13, 24)
    norm.load_stats(stats)
    seq = _seq(4, 2.0)
    cur, nxt = torch.tensor(seq.current_pose), torch.tensor(seq.next_pose)
    target = norm.target(cur, nxt)
    assert torch.isfinite(target).all() and (target[:, :4] == 0).all()
    np.testing.assert_allclose(norm.pose_from_output(cur, target).numpy(), seq.next_pose, atol=1e-6)
    # an output on a constant dimension cannot move the pose there
    noisy = target.clone()
    noisy[:, :4] += 5.0
    np.testing.assert_allclose(norm.pose_from_output(cur, noisy)[:, :4].numpy(), seq.next_pose[:, :4])
    calib = norm.calibration(torch.ones(2, 24))
    assert (calib == 0).all()


def test_stats_come_from_the_sequences_given() -> None:
    a = fit_stats([_seq(10, 0.0)], np.zeros((1, 24)))
    b = fit_stats([_seq(10, 0.0), _seq(10, 100.0)], np.zeros((1, 24)))
    assert a["pose_mean"][4] < b["pose_mean"][4]
    with pytest.raises(ValueError, match=r"^cannot fit normalisation statistics on an empty set of training trials$"):
        fit_stats([], np.zeros((1, 24)))


def test_normalizer_refuses_stats_of_another_shape() -> None:
    stats = fit_stats([_seq(5, 0.0)], np.zeros((1, 24)))
    with pytest.raises(ValueError, match="statistic state_mean has shape"):
        Normalizer(26, 24).load_stats(stats)


def _about_z(degrees: list[float]) -> torch.Tensor:
    """(B, 7) poses at the origin turned about z by each angle."""
    quat = Rotation.from_euler("z", np.asarray(degrees)[:, None], degrees=True).as_quat()  # (B, 4) xyzw
    return torch.from_numpy(np.concatenate([quat, np.zeros((len(degrees), 3))], axis=1))


def test_rotation_error_is_per_sample_and_zero_for_equal_rotations() -> None:
    angles = rotation_error_deg(_about_z([30.0, 10.0])[:, :4], _about_z([0.0, 0.0])[:, :4])
    np.testing.assert_allclose(angles.numpy(), [30.0, 10.0], atol=1e-6)  # one angle per sample, not a sum
    quats = torch.from_numpy(np.random.default_rng(1).normal(size=(500, 4)))  # unnormalised on purpose
    same = rotation_error_deg(quats, quats.clone())
    assert torch.isfinite(same).all() and float(same.max()) < 1e-5  # rounding never pushes cos past 1


def test_metric_edge_cases() -> None:
    metric = PoseErrors()
    # a single sample is its own mean; an error of exactly 0.01 is not above 0.01
    err = torch.zeros(1, 7, dtype=torch.float64)
    err[0, 0], err[0, 1] = 0.01, 0.1 + 1e-12  # the max keeps float64 digits
    true = _about_z([0.0])
    pred = _about_z([30.0])
    pred[0, 4] = 3.0
    metric.update(err, torch.zeros_like(err), pred, true)
    out = {k: float(v) for k, v in metric.compute().items()}
    assert out["E>0.01"] == pytest.approx(100 / 7)  # only the 0.1 counts
    assert out["MAE"] == pytest.approx(0.1 + 1e-12, rel=1e-13, abs=0)
    assert out["pos_mm"] == pytest.approx(3.0) and out["rot_deg"] == pytest.approx(30.0)
    # a second batch adds to the sums, it does not replace them
    metric.update(
        torch.zeros(2, 7, dtype=torch.float64),
        torch.zeros(2, 7, dtype=torch.float64),
        _about_z([10.0, 10.0]),
        _about_z([0.0, 0.0]),
    )
    out = {k: float(v) for k, v in metric.compute().items()}
    assert out["rot_deg"] == pytest.approx((30.0 + 10.0 + 10.0) / 3)
    assert out["pos_mm"] == pytest.approx(3.0 / 3)


def test_constant_velocity_takes_any_leading_dimensions() -> None:
    rng = np.random.default_rng(2)
    cur, prev = (torch.from_numpy(rng.normal(size=(2, 3, 7))) for _ in range(2))  # (B, H, 7)
    batched = constant_velocity(cur, prev)
    rows = torch.stack([constant_velocity(cur[i], prev[i]) for i in range(2)])  # (B, H, 7) row by row
    torch.testing.assert_close(batched, rows)
    np.testing.assert_allclose(batched[..., :4].norm(dim=-1).numpy(), 1.0)
    assert batched.shape == (2, 3, 7)
