from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dlfd_lightning.data.stats import fit_stats
from dlfd_lightning.data.windows import TrialSequence
from dlfd_lightning.evaluation.baselines import BASELINES, constant_velocity, last_command, persistence
from dlfd_lightning.evaluation.metrics import PoseErrors, reported_steps, rotation_error_deg, split_step_key, step_key
from dlfd_lightning.models.normalizer import Normalizer


def _one_step(x: np.ndarray) -> torch.Tensor:
    """(B, 7) -> (B, 1, 7): a horizon of one step."""
    return torch.tensor(x)[:, None, :]


def test_metrics_match_a_direct_computation() -> None:
    rng = np.random.default_rng(0)
    pred_z, true_z = rng.normal(size=(2, 50, 7)) * 0.02
    pose = np.tile([0, 0, 0, 1, 0, 0, 0], (50, 1)).astype(float)
    moved = pose.copy()
    moved[:, 4] += 3.0  # 3 mm off in x
    metric = PoseErrors()
    for half in (slice(0, 20), slice(20, 50)):  # two batches accumulate like one
        args = (_one_step(a[half]) for a in (pred_z, true_z, moved, pose))
        metric.update(*args, torch.ones(len(pose[half]), 1, dtype=torch.bool))
    out = metric.compute()
    err = np.abs(pred_z - true_z)
    assert float(out["MAE"]) == pytest.approx(err.max())
    assert float(out["AE"]) == pytest.approx(err.mean())
    assert float(out["MSE"]) == pytest.approx((err**2).mean())
    assert float(out["E>0.01"]) == pytest.approx(100 * (err > 0.01).mean())
    assert float(out["pos_mm"]) == pytest.approx(3.0)
    assert float(out["rot_deg"]) == pytest.approx(0.0, abs=1e-6)


def test_metrics_are_per_horizon_step_over_the_labels_that_exist() -> None:
    rng = np.random.default_rng(3)
    pred_z, true_z = (torch.from_numpy(rng.normal(size=(6, 3, 7)) * 0.02) for _ in range(2))  # (B, H, 7)
    pose = torch.zeros(6, 3, 7, dtype=torch.float64)
    pose[..., 3] = 1.0
    moved = pose.clone()
    moved[..., 4] = torch.arange(1.0, 4.0)  # step h is h mm off
    mask = torch.ones(6, 3, dtype=torch.bool)
    mask[4:, 1:] = False  # the last two windows are near the trial's end: steps 2 and 3 have no label ...
    pred_z[4:, 1:] = 1e6  # ... and whatever was predicted there must not count
    moved[4:, 1:, 4] = 1e6
    metric = PoseErrors(horizon=3)
    metric.update(pred_z, true_z, moved, pose, mask)
    out = metric.compute()
    assert out["pos_mm"].tolist() == pytest.approx([1.0, 2.0, 3.0])
    for h, rows in ((0, slice(0, 6)), (1, slice(0, 4)), (2, slice(0, 4))):
        err = (pred_z[rows, h] - true_z[rows, h]).abs()
        assert float(out["MAE"][h]) == pytest.approx(float(err.max()))
        assert float(out["AE"][h]) == pytest.approx(float(err.mean()))
        assert float(out["MSE"][h]) == pytest.approx(float(err.square().mean()))
        assert float(out["E>0.01"][h]) == pytest.approx(100 * float((err > 0.01).double().mean()))
    assert out["rot_deg"].tolist() == pytest.approx([0.0, 0.0, 0.0], abs=1e-6)  # nothing from the masked labels
    turned = PoseErrors(horizon=3)
    rotated = moved.clone()
    rotated[:, 0, :4] = _about_z([30.0] * 6)[:, :4]  # the first step only is 30 degrees off
    turned.update(pred_z, true_z, rotated, pose, mask)
    assert turned.compute()["rot_deg"].tolist() == pytest.approx([30.0, 0.0, 0.0], abs=1e-5)  # per step
    with pytest.raises(ValueError, match=r"PoseErrors\(horizon=3\) takes \(B, 3, 7\) poses and a \(B, 3\) mask"):
        metric.update(pred_z[:, :1], true_z[:, :1], moved[:, :1], pose[:, :1], mask[:, :1])


def test_rotation_error_is_the_relative_angle_and_sign_invariant() -> None:
    q1 = Rotation.from_euler("z", 10, degrees=True).as_quat()
    q2 = Rotation.from_euler("z", 40, degrees=True).as_quat()
    angle = rotation_error_deg(torch.from_numpy(q1[None]), torch.from_numpy(-q2[None]))  # (1, 4) each
    assert float(angle) == pytest.approx(30.0, abs=1e-6)


def test_baselines_by_hand_at_every_horizon_step() -> None:
    prev = torch.tensor([[0.0, 0, 0, 1, 1, 2, 3]], dtype=torch.float64)
    cur = torch.tensor([[0.0, 0, 0, 1, 1.5, 2, 2]], dtype=torch.float64)  # the last step: +0.5, 0, -1
    sent = torch.tensor([[0.0, 0, 0, 1, 1.7, 2.1, 1.9]], dtype=torch.float64)  # the command of t-1
    assert persistence(cur, prev, sent, 3)[0].tolist() == [cur[0].tolist()] * 3
    cv = constant_velocity(cur, prev, sent, 3)[0]  # (H, 7): h steps of the last measured step
    assert cv[:, 4:].tolist() == [[2.0, 2.0, 1.0], [2.5, 2.0, 0.0], [3.0, 2.0, -1.0]]
    lc = last_command(cur, prev, sent, 2)[0]
    torch.testing.assert_close(lc[:, 4:], torch.tensor([[2.2, 2.1, 0.9], [2.7, 2.1, -0.1]], dtype=torch.float64))
    assert (lc[:, 3] == 1.0).all() and (cv[:, 3] == 1.0).all()
    # at a trial's first sample the window gives the pose as previous pose and last command: persistence
    assert torch.equal(constant_velocity(cur, cur, cur, 2), persistence(cur, cur, cur, 2))
    assert torch.equal(last_command(cur, cur, cur, 2), persistence(cur, cur, cur, 2))
    assert list(BASELINES) == ["persistence", "constant_velocity", "last_command"]


def test_extrapolated_quaternions_are_renormalised() -> None:
    turn = _about_z([0.0, 20.0])  # (2, 7): the pose at t-1 and t
    poses = last_command(turn[1:], turn[:1], turn[1:], 4)[0]  # (H, 7)
    np.testing.assert_allclose(poses[:, :4].norm(dim=-1).numpy(), 1.0)
    assert rotation_error_deg(poses[:1, :4], turn[1:, :4]).item() > 15  # it turned on


def _seq(n: int, shift: float) -> TrialSequence:
    pose = np.tile([0, 0, 0, 1, 0, 0, 0], (n, 1)).astype(float)
    pose[:, 4] = shift + np.arange(n) * 0.04
    nxt = pose.copy()
    nxt[:, 4] += 0.04
    state = np.concatenate([pose, np.zeros((n, 6))], axis=1)
    return TrialSequence(1, state, pose, nxt, [np.zeros((n, 2))])


def _residuals(stats_horizon: int, reference: str) -> np.ndarray:
    stats = fit_stats([_seq(10, 0.0), _seq(10, 5.0)], np.ones((2, 24)), reference, stats_horizon)
    return stats["residual_std"]


def test_residual_spread_is_fitted_per_step_and_reference() -> None:
    # the command leads the pose by +0.04 mm in x, which also moves by 0.04 mm a sample
    persistence_std = _residuals(2, "persistence")  # residuals 0.04 (step 1) and 0.08 (step 2), never 0 ...
    np.testing.assert_allclose(persistence_std[:, 4], [0.04, 0.08], atol=1e-12)  # ... rms, not centred
    assert persistence_std[:, :4].max() == 0 and persistence_std[:, 5:].max() == 0  # nothing else moves
    # last command + step: exact after the first sample, where it falls back to persistence (0.04 off)
    np.testing.assert_allclose(_residuals(1, "last_command")[0, 4], np.sqrt(2 * 0.04**2 / 20), atol=1e-12)
    with pytest.raises(ValueError, match="reference must be one of"):
        _residuals(1, "oracle")
    # the default is the paper's target: one step, the residual to last_command
    default = fit_stats([_seq(10, 0.0)], np.ones((2, 24)))
    np.testing.assert_array_equal(
        default["residual_std"], fit_stats([_seq(10, 0.0)], np.ones((2, 24)), "last_command", 1)["residual_std"]
    )
    assert default["residual_std"].shape == (1, 7)
    # a step that only one label reaches (a 2-sample trial, step 2) is the rms of that one label
    short = fit_stats([_seq(2, 0.0)], np.ones((2, 24)), "persistence", 2)["residual_std"]
    np.testing.assert_allclose(short[:, 4], [0.04, 0.08], atol=1e-12)


def test_residual_scale_is_in_label_z_units_with_one_factor_per_step() -> None:
    def seq(shift: float) -> TrialSequence:
        n = 12
        pose = np.tile([0, 0, 0, 1, 0, 0, 0], (n, 1)).astype(float)
        pose[:, 4] = shift + np.arange(n) * 0.04
        pose[:, 5] = 10 * shift  # y differs between trials only: a large label spread
        nxt = pose.copy()
        nxt[:, 4] += 0.04  # x: the command leads by 0.04 mm
        nxt[:, 5] += 1e-6 * (-1) ** np.arange(n)  # y: a residual far below its label spread
        return TrialSequence(1, np.zeros((n, 1)), pose, nxt, [np.zeros((n, 2))])

    stats = fit_stats([seq(0.0), seq(5.0)], np.ones((2, 24)), "persistence", 1)
    scale, label = stats["residual_std"][0], stats["pose_std"]
    assert scale[4] > 0 and scale[5] > 0 and scale[:4].max() == 0 and scale[6] == 0
    np.testing.assert_allclose(scale[5] / scale[4], label[5] / label[4])  # one z-unit factor for both
    # in those units the y residual is negligible beside x: it cannot fill the loss with its noise
    z = np.array([0.04 / scale[4], 1e-6 / scale[5]])
    assert z[1] < 1e-3 * z[0]
    np.testing.assert_allclose(np.sqrt((z**2).mean()), 1.0, rtol=0.05)  # the baseline's mean square is 1


def test_normalizer_round_trips_and_keeps_constant_dims_exact() -> None:
    stats = fit_stats([_seq(10, 0.0), _seq(10, 5.0)], np.ones((2, 24)), "persistence", 2)
    norm = Normalizer(13, 24, horizon=2)
    norm.load_stats(stats)
    seq = _seq(4, 2.0)
    cur = torch.tensor(seq.current_pose)  # (T, 7)
    reference = persistence(cur, cur, cur, 2)  # (T, H, 7)
    labels = torch.stack([torch.tensor(seq.next_pose), torch.tensor(seq.next_pose) + 0.04 * (torch.arange(7) == 4)], 1)
    target = norm.target(reference, labels)  # (T, H, 7)
    assert torch.isfinite(target).all() and (target[..., :4] == 0).all()
    torch.testing.assert_close(target[..., 4], torch.ones(4, 2))  # 0.04 and 0.08 mm: one spread each
    np.testing.assert_allclose(norm.pose_from_output(reference, target).numpy(), labels.numpy(), atol=1e-12)
    assert torch.equal(norm.pose_from_output(reference, torch.zeros_like(target)), reference)  # zero: the reference
    # an output on a constant dimension cannot move the pose there
    noisy = target.clone()
    noisy[..., 5:] += 5.0
    np.testing.assert_allclose(norm.pose_from_output(reference, noisy)[..., 5:].numpy(), labels[..., 5:].numpy())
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
    one = torch.ones(1, 1, dtype=torch.bool)
    metric.update(err[:, None], torch.zeros_like(err)[:, None], pred[:, None], true[:, None], one)
    out = {k: float(v) for k, v in metric.compute().items()}
    assert out["E>0.01"] == pytest.approx(100 / 7)  # only the 0.1 counts
    assert out["MAE"] == pytest.approx(0.1 + 1e-12, rel=1e-13, abs=0)
    assert out["pos_mm"] == pytest.approx(3.0) and out["rot_deg"] == pytest.approx(30.0)
    # a second batch adds to the sums, it does not replace them
    metric.update(
        torch.zeros(2, 1, 7, dtype=torch.float64),
        torch.zeros(2, 1, 7, dtype=torch.float64),
        _about_z([10.0, 10.0])[:, None],
        _about_z([0.0, 0.0])[:, None],
        torch.ones(2, 1, dtype=torch.bool),
    )
    out = {k: float(v) for k, v in metric.compute().items()}
    assert out["rot_deg"] == pytest.approx((30.0 + 10.0 + 10.0) / 3)
    assert out["pos_mm"] == pytest.approx(3.0 / 3)


@pytest.mark.parametrize("name", ["persistence", "constant_velocity", "last_command"])
def test_baselines_take_any_leading_dimensions(name: str) -> None:
    rng = np.random.default_rng(2)
    cur, prev, sent = (torch.from_numpy(rng.normal(size=(2, 3, 7))) for _ in range(3))  # (B, S, 7)
    fn = BASELINES[name]
    batched = fn(cur, prev, sent, 4)  # (B, S, H, 7)
    rows = torch.stack([fn(cur[i], prev[i], sent[i], 4) for i in range(2)])  # row by row
    torch.testing.assert_close(batched, rows)
    assert batched.shape == (2, 3, 4, 7)


def test_reported_steps_and_their_keys() -> None:
    assert reported_steps(1) == [1]
    assert reported_steps(7) == [1, 5, 7]  # the steps within the horizon, and always its last
    assert reported_steps(25) == [1, 5, 10, 25] and reported_steps(40) == [1, 5, 10, 25, 40]
    assert step_key("pos_mm", 1) == "pos_mm" and step_key("MAE", 10) == "MAE@10"
    for metric, step in (("pos_mm", 1), ("E>0.01", 5), ("cover95_cal", 25)):
        assert split_step_key(step_key(metric, step)) == (metric, step)


def test_rotation_error_normalises_each_quaternion_of_a_horizon() -> None:
    turned = _about_z([0.0, 40.0])[:, :4]  # (2, 4)
    pred = torch.stack([turned[0], turned[0], turned[0]])[None]  # (1, H=3, 4), unit
    true = torch.stack([turned[0] * 3.0, turned[1] * 0.5, turned[0] * 2.0])[None]  # (1, 3, 4), not unit
    angles = rotation_error_deg(pred, true)  # (1, 3)
    np.testing.assert_allclose(angles[0].numpy(), [0.0, 40.0, 0.0], atol=1e-5)
