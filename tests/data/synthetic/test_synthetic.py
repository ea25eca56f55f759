"""Tests of the synthetic d-lfd generator: layout, units, sync, determinism and the physics of the label."""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
from helpers import read_video

from dlfd_lightning.core.constants import ALL_VIEWS
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.synthetic import _rig, _scene
from dlfd_lightning.data.synthetic import dataset as synthetic
from dlfd_lightning.data.synthetic import motion as synthetic_motion
from dlfd_lightning.data.synthetic.dataset import (
    frame_of_sample,
    joints_from_poses,
    sample_trial_params,
    simulate_trial,
    write_synthetic_dataset,
)

SEED = 7
TRIALS = 3
SAMPLES = (20, 30)
SCALE = np.array([640 / 310, 480 / 244])  # video px * SCALE = g


# Helpers -------------------------------------------------------------------------------------------------


def load_cells(root: Path, trial: int) -> list[list[np.ndarray]]:
    data = scipy.io.loadmat(root / "Data" / str(trial) / "Data.mat")["Data"]
    return [[np.asarray(v) for v in data[0, t][0]] for t in range(data.shape[1])]


def field(cells: list[list[np.ndarray]], i: int) -> np.ndarray:
    return np.stack([c[i] for c in cells])  # (N, ...)


def start_seconds(root: Path) -> dict[int, float]:
    with (root / "sync_start_s.csv").open() as f:
        return {int(row["trial"]): float(row["start_s"]) for row in csv.DictReader(f)}


def video_info(path: Path) -> tuple[float, tuple[int, int]]:
    """A video's frame rate and (width, height), from its container."""
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    fps = cap.get(cv2.CAP_PROP_FPS)
    size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    cap.release()
    return fps, size


def redness(frame: np.ndarray) -> np.ndarray:
    f = frame.astype(np.int32)  # (H, W, 3) BGR
    return f[..., 2] - np.maximum(f[..., 0], f[..., 1])


def calibration(root: Path) -> np.ndarray:
    return np.loadtxt(root / "Data" / "calibrationData.csv", delimiter=",")  # (12, 12)


def base_to_camera(row: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = row[:9].reshape(3, 3), row[9:]
    return t


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_synthetic_dataset(tmp_path_factory.mktemp("synth") / "root", trials=TRIALS, seed=SEED, samples=SAMPLES)


# Layout and shapes ---------------------------------------------------------------------------------------


def test_layout(root: Path) -> None:
    data = root / "Data"
    for n in range(1, TRIALS + 1):
        assert sorted(p.name for p in (data / str(n)).iterdir()) == sorted(
            ["Data.mat", *(f"{v}.mp4" for v in ALL_VIEWS)]
        )
    for arm in (1, 2):
        for pair in (1, 2, 3):
            assert (data / f"Eye2HandResult_R{arm}_P{pair}.mat").is_file()
    assert (root / "sync_start_s.csv").read_text().splitlines()[0] == "trial,start_s"
    starts = start_seconds(root)
    assert sorted(starts) == list(range(1, TRIALS + 1))
    for s in starts.values():
        assert 2.9 <= s <= 7.1 and abs(s * 20 - round(s * 20)) < 1e-9
    assert not list(root.parent.glob(".root.partial-*"))


def test_data_mat_cells(root: Path) -> None:
    sizes = [float(v) for v in (root / "Data" / "DatasetSize.csv").read_text().strip().split(",")]
    assert (root / "Data" / "DatasetSize.csv").read_text().endswith(".0\n")
    assert len(sizes) == TRIALS
    for n in range(1, TRIALS + 1):
        raw = scipy.io.loadmat(root / "Data" / str(n) / "Data.mat")["Data"]
        assert raw.dtype == object and raw.shape[0] == 1 and raw[0, 0].shape == (1, 8)
        assert SAMPLES[0] <= raw.shape[1] <= SAMPLES[1] and raw.shape[1] == sizes[n - 1]
        cells = load_cells(root, n)
        shapes = [(6, 1), (6, 1), (4, 4), (4, 4), (4, 4), (4, 4), (8, 2), (1, 3)]
        assert all(tuple(v.shape) == s for c in cells for v, s in zip(c, shapes, strict=True))
        poses = np.concatenate([field(cells, i) for i in (2, 3, 4, 5)])  # (4N, 4, 4)
        np.testing.assert_array_equal(poses[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (len(poses), 1)))
        rot = poses[:, :3, :3]
        np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
        dist = np.linalg.norm(poses[:, :3, 3], axis=1)
        assert np.all((dist > 0.1) & (dist < 0.4)), "translations must be metres from the RCM, like the real ~0.2 m"
        g = field(cells, 6)  # (N, 8, 2)
        np.testing.assert_array_equal(g[:, 6], g[:, 5])
        np.testing.assert_array_equal(g[:, 7], g[:, 5])
        assert np.all((g[:, :6] > 0) & (g[:, :6] < [640, 480])), "g is in the original ~640x480 pixels"
        h = field(cells, 7)[:, 0]  # (N, 3)
        assert np.all((h[:, 2] > 80) & (h[:, 2] < 250)), "h is mm in front of camera 3"


def test_joints_follow_the_rcm_geometry(root: Path) -> None:
    cells = load_cells(root, 1)
    for joint_field, pose_field in ((0, 2), (1, 3)):
        q, pose = field(cells, joint_field)[:, :, 0], field(cells, pose_field)  # (N, 6), (N, 4, 4)
        rot = _rig.rotation
        shaft = rot(1, q[:, 0]) @ rot(0, q[:, 1])  # (N, 3, 3)
        np.testing.assert_allclose(shaft @ np.array([0.0, 0.0, -1.0]) * q[:, 2:3], pose[:, :3, 3], atol=1e-12)
        full = shaft @ rot(2, q[:, 3]) @ rot(0, q[:, 4]) @ rot(1, q[:, 5])
        np.testing.assert_allclose(full, pose[:, :3, :3], atol=1e-12)
        assert np.all(np.abs(np.diff(q[:, [0, 1, 3, 4, 5]], axis=0)) < 0.5), "angles are unwrapped over time"
    np.testing.assert_allclose(joints_from_poses(field(cells, 2)), field(cells, 0)[:, :, 0], atol=1e-12)


def test_calibration_files(root: Path) -> None:
    rows = calibration(root)
    assert rows.shape == (12, 12)
    names = [f"R{arm}_P{pair}" for arm in (1, 2) for pair in (1, 2, 3)]
    for i, name in enumerate(names):
        y = scipy.io.loadmat(root / "Data" / f"Eye2HandResult_{name}.mat")["Y_"]
        left = base_to_camera(rows[2 * i])
        np.testing.assert_allclose(left, y, atol=1e-6)
        right = np.vstack([rows[2 * i + 1].reshape(3, 4), [0, 0, 0, 1]])  # even rows are 3x4 [R|t] row-major
        np.testing.assert_allclose(right[:3, :3] @ right[:3, :3].T, np.eye(3), atol=1e-8)
        # the right camera of a pair is the left one moved 5 mm along its x axis
        left_to_right = right @ np.linalg.inv(left)
        np.testing.assert_allclose(left_to_right[:3, :3], np.eye(3), atol=1e-8)
        np.testing.assert_allclose(left_to_right[:3, 3], [-5.0, 0.0, 0.0], atol=1e-6)


@pytest.mark.real_data
def test_same_structure_as_the_real_dataset(root: Path, real_root: Path) -> None:
    """One reader serves both: the same loadmat structure, dtypes, CSV shapes and video geometry."""
    for kwargs in ({}, {"squeeze_me": True}):
        real = scipy.io.loadmat(real_root / "Data" / "1" / "Data.mat", **kwargs)["Data"]
        synth = scipy.io.loadmat(root / "Data" / "1" / "Data.mat", **kwargs)["Data"]
        assert real.ndim == synth.ndim and real.dtype == synth.dtype == object
        real_cell, synth_cell = real.flat[0], synth.flat[0]
        assert real_cell.shape == synth_cell.shape
        for a, b in zip(real_cell.flat, synth_cell.flat, strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape
    real_calibration = np.loadtxt(real_root / "Data" / "calibrationData.csv", delimiter=",")
    assert real_calibration.shape == calibration(root).shape == (12, 12)
    formats = {
        "Data/DatasetSize.csv": r"\d+\.0(,\d+\.0)*\n",
        "sync_start_s.csv": r"trial,start_s\n(\d+,\d+(\.\d+)?\n)+",
    }
    for name, pattern in formats.items():
        assert re.fullmatch(pattern, (real_root / name).read_text()), name
        assert re.fullmatch(pattern, (root / name).read_text()), name
    real_fps, real_size = video_info(real_root / "Data" / "1" / "p1_left.mp4")
    fps, size = video_info(root / "Data" / "1" / "p1_left.mp4")
    assert (fps, size) == (real_fps, real_size)


# Videos and sync -----------------------------------------------------------------------------------------


def test_videos_match_the_sync_rule(root: Path) -> None:
    starts = start_seconds(root)
    for n in range(1, TRIALS + 1):
        count = len(load_cells(root, n))
        lengths = set()
        for view in ALL_VIEWS:
            video = root / "Data" / str(n) / f"{view}.mp4"
            frames, (fps, size) = read_video(video), video_info(video)
            assert size == (310, 244) and fps == pytest.approx(25.0) and frames[0].shape == (244, 310, 3)
            lengths.add(len(frames))
        assert len(lengths) == 1, f"trial {n}: views differ in frame count {lengths}"
        (length,) = lengths
        assert length == math.floor(starts[n] * 25 + 0.5 + 1e-9) + count


@pytest.mark.parametrize("n_samples", [20, 129, 220])
def test_frame_of_sample_is_one_frame_per_sample(n_samples: int) -> None:
    for ticks in range(58, 143):  # start_s 2.9 .. 7.1 s on the 0.05 s grid
        start_s = ticks / 20
        n_frames = (5 * ticks + 2) // 4 + n_samples
        frames = frame_of_sample(start_s, n_frames, n_samples)
        np.testing.assert_array_equal(frames, math.floor(start_s * 25 + 1e-9) + np.arange(n_samples))
        assert frames[-1] < n_frames
        # the float form of the rule agrees once it tolerates rounding at exact frame edges
        span = (n_frames / 25 - start_s) / n_samples
        floats = np.floor((start_s + np.arange(n_samples) * span) * 25 + 1e-6).astype(int)
        np.testing.assert_array_equal(floats, frames)


def test_red_cross_at_g_and_absent_before_start(root: Path) -> None:
    starts = start_seconds(root)
    for n in range(1, TRIALS + 1):
        g = field(load_cells(root, n), 6)  # (N, 8, 2)
        for index in (0, 3, 4):
            frames = read_video(root / "Data" / str(n) / f"{ALL_VIEWS[index]}.mp4")
            sample_frames = frame_of_sample(starts[n], len(frames), len(g))
            for k in (0, len(g) // 2, len(g) - 1):
                u, v = g[k, index] / SCALE
                red = redness(frames[sample_frames[k]])
                ys, xs = np.nonzero(red > 150)
                assert len(xs) >= 8, f"trial {n} {ALL_VIEWS[index]} sample {k}: no red cross"
                # all strongly red pixels form the cross around g: none far away, centred on it
                assert np.all(np.hypot(xs - u, ys - v) < 8.0)
                assert abs(xs.mean() - u) < 1.5 and abs(ys.mean() - v) < 1.5
            for still in (0, sample_frames[0] - 1):
                assert redness(frames[still]).max() < 150, f"trial {n}: red cross before start_s"


def test_a_camera_offset_moves_the_cameras_and_nothing_else(root: Path, tmp_path: Path) -> None:
    moved = write_synthetic_dataset(
        tmp_path / "moved", trials=1, seed=SEED, samples=SAMPLES, views=["p1_left"], camera_offset=(25.0, 8.0, 10.0)
    )
    ours, theirs = load_cells(root, 1), load_cells(moved, 1)
    for i in range(6):  # both arms' joints and poses, the commands: the same trial
        np.testing.assert_array_equal(field(ours, i), field(theirs, i))
    # the calibration follows the moved cameras (every view's), the cross track g with it
    assert np.abs(calibration(root) - calibration(moved)).max(axis=1).min() > 1.0  # every row moved
    g = field(theirs, 6)  # (N, 8, 2)
    assert np.abs(field(ours, 6)[:, :6] - g[:, :6]).mean() > 10.0
    frames = read_video(moved / "Data" / "1" / "p1_left.mp4")
    k = len(g) // 2
    u, v = g[k, 0] / SCALE
    ys, xs = np.nonzero(redness(frames[frame_of_sample(start_seconds(moved)[1], len(frames), len(g))[k]]) > 150)
    assert len(xs) >= 8 and abs(xs.mean() - u) < 1.5 and abs(ys.mean() - v) < 1.5  # the cross is where g says


# Determinism ---------------------------------------------------------------------------------------------


def assert_same_data(a: Path, b: Path) -> None:
    for n in range(1, TRIALS + 1):
        for x, y in zip(load_cells(a, n), load_cells(b, n), strict=True):
            for u, v in zip(x, y, strict=True):
                np.testing.assert_array_equal(u, v)
    for name in ("Data/DatasetSize.csv", "Data/calibrationData.csv", "sync_start_s.csv"):
        assert (a / name).read_text() == (b / name).read_text()


def test_same_seed_same_data_whatever_the_views(root: Path, tmp_path: Path) -> None:
    again = write_synthetic_dataset(tmp_path / "again", trials=TRIALS, seed=SEED, samples=SAMPLES, views=())
    assert_same_data(root, again)


def test_different_seed_different_data(root: Path, tmp_path: Path) -> None:
    other = write_synthetic_dataset(tmp_path / "other", trials=TRIALS, seed=SEED + 1, samples=SAMPLES, views=())
    assert not np.allclose(field(load_cells(root, 1), 3)[0], field(load_cells(other, 1), 3)[0])


def test_workers_do_not_change_the_output(root: Path, tmp_path: Path) -> None:
    two = write_synthetic_dataset(
        tmp_path / "two", trials=TRIALS, seed=SEED, samples=SAMPLES, views=["p2_right"], workers=2
    )
    assert_same_data(root, two)
    for n in range(1, TRIALS + 1):
        name = f"Data/{n}/p2_right.mp4"
        assert (root / name).read_bytes() == (two / name).read_bytes()


# The label ----------------------------------------------------------------------------------------------


def test_f_keeps_d_rotation_and_d_tracks_f_with_a_lag(root: Path) -> None:
    residuals = []
    for n in range(1, TRIALS + 1):
        cells = load_cells(root, n)
        d, f = field(cells, 3), field(cells, 5)  # (N, 4, 4) m
        np.testing.assert_array_equal(f[:, :3, :3], d[:, :3, :3])
        np.testing.assert_array_equal(d[:, :3, :3], np.broadcast_to(d[0, :3, :3], d[:, :3, :3].shape))
        pos, cmd = d[:, :3, 3] * 1000, f[:, :3, 3] * 1000  # (N, 3) mm
        # the servo closes TRACKING of the offset per sample: what is left is its noise w
        residuals.append(pos[1:] - pos[:-1] - synthetic_motion.TRACKING * (cmd[:-1] - pos[:-1]))
    w = np.concatenate(residuals)
    noise = synthetic_motion.SERVO_NOISE
    assert abs(w.mean()) < noise / 3 and 0.6 * noise < w.std() < 1.4 * noise, "d_{t+1} = d_t + a (f_t - d_t) + w"


def test_label_is_the_gain_times_the_mark_error(root: Path) -> None:
    """f - d = k_t (X_exit - M_t) / a + r_t, with M_t read back from h through the R2_P2 calibration."""
    camera3_from_base2 = base_to_camera(calibration(root)[8])  # row 9: R2_P2, base of Arm 2 -> P2 left
    for n in range(1, TRIALS + 1):
        cells = load_cells(root, n)
        traj = simulate_trial(sample_trial_params(SEED, n, SAMPLES))
        base_from_world = np.linalg.inv(synthetic.build_rig().base_to_world[1])
        h = field(cells, 7)[:, 0]  # (N, 3) mm in camera 3
        mark = (np.c_[h, np.ones(len(h))] @ np.linalg.inv(camera3_from_base2).T)[:, :3]  # (N, 3) base 2, mm
        exit_point = base_from_world[:3, :3] @ traj.exit_point + base_from_world[:3, 3]
        step = (field(cells, 5)[:, :3, 3] - field(cells, 3)[:, :3, 3]) * 1000  # (N, 3) mm
        jitter = traj.setpoint_jitter @ base_from_world[:3, :3].T  # (N, 3) in base 2
        controller = traj.gain[:, None] * (exit_point - mark) / synthetic_motion.TRACKING
        np.testing.assert_allclose(step, controller + jitter, atol=1e-5)
        assert traj.gain[0] == 0.0 and synthetic_motion.GAIN[0] <= traj.gain.max() <= synthetic_motion.GAIN[1]


def test_command_direction_follows_the_mark_offset_across_trials() -> None:
    """The early commands point against the mark's random offset: the label depends on the mark."""
    pushes, offsets = [], []
    for n in range(1, 25):
        params = sample_trial_params(3, n, (150, 150))
        traj = simulate_trial(params)
        pushes.append((traj.command[:60] - traj.arm2[:60, :3, 3]).sum(axis=0)[:2])  # (2,) mm, world x y
        nominal = params.needle_point(np.array(params.exit_angle)) - _rig.TISSUE_REST_ORIGIN
        offsets.append((params.mark_local - nominal)[:2])  # (2,) mark offset in tissue x y
    p, o = np.array(pushes), np.array(offsets)
    for axis in (0, 1):
        assert np.corrcoef(p[:, axis], -o[:, axis])[0, 1] > 0.6


def test_the_last_command_plus_the_last_step_is_the_strongest_rule_and_the_tremor_leaves_room() -> None:
    """As in the real recordings: persistence >> constant velocity > last command + step. The set-point's tremor
    is white, so the last command carries its last jump, which the next command does not repeat: the rule errs
    by about two tremors (sqrt 2 e), and a predictor that knows the controller's output (from the mark, which
    the images show) and the commands sent errs by one (e) at best, about 30% less."""
    errors: dict[str, list[np.ndarray]] = {"persistence": [], "constant_velocity": [], "last_command": []}
    knowing_the_controller = []
    for n in range(1, 9):
        traj = simulate_trial(sample_trial_params(0, n, (200, 200)))
        d, f = traj.arm2[:-1, :3, 3], traj.command  # (N, 3) mm
        step = d[1:-1] - d[:-2]  # (N - 2, 3): the step into t, for t = 1 .. N - 2
        errors["persistence"].append(f[1:-1] - d[1:-1])
        errors["constant_velocity"].append(f[1:-1] - (d[1:-1] + step))
        errors["last_command"].append(f[1:-1] - (f[:-2] + step))
        controller = traj.gain[:, None] * (traj.exit_point - traj.mark[:-1]) / synthetic_motion.TRACKING
        label = controller + traj.setpoint_jitter
        np.testing.assert_allclose(f - d, label, atol=1e-12)  # what only the mark (images) and r explain
        # the best guess of f[t] from d[t] and the controller, r[t] unknown: its expectation, b r[t-1]
        tremor = f[:-2] - d[:-2] - controller[:-2]  # (N - 2, 3): r[t-1], from the command sent and the mark
        guess = d[1:-1] + controller[1:-1] + synthetic_motion.SETPOINT_MEMORY * tremor
        knowing_the_controller.append(f[1:-1] - guess)
    mean = {k: float(np.linalg.norm(np.concatenate(v), axis=1).mean()) for k, v in errors.items()}
    assert (
        mean["persistence"] > 1.5 * mean["constant_velocity"] and mean["constant_velocity"] > 1.5 * mean["last_command"]
    )
    jitter = synthetic_motion.SETPOINT_JITTER * np.sqrt(8 / np.pi)  # the mean norm of 3-D N(0, e^2) noise
    assert 1.25 * jitter < mean["last_command"] < 1.6 * jitter, mean
    best = float(np.linalg.norm(np.concatenate(knowing_the_controller), axis=1).mean())
    assert 0.9 * jitter < best < 1.1 * jitter and best < 0.8 * mean["last_command"], (best, mean)


def test_arm2_moves_millimetres_over_a_trial() -> None:
    travel = []
    for n in range(1, 21):
        d = simulate_trial(sample_trial_params(0, n)).arm2[:, :3, 3]
        travel.append(np.linalg.norm(d.max(axis=0) - d.min(axis=0)))
    assert 4.0 < np.median(travel) < 15.0 and max(travel) < 25.0


# Failure handling ----------------------------------------------------------------------------------------


def test_refuses_a_non_empty_out(tmp_path: Path) -> None:
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(DatasetError, match="taken"):
        write_synthetic_dataset(out, trials=1, samples=SAMPLES, views=())
    assert (out / "keep.txt").read_text() == "x"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert write_synthetic_dataset(empty, trials=1, samples=SAMPLES, views=()) == empty
    assert (empty / "Data" / "1" / "Data.mat").is_file()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"trials": 0}, r"trials=0: need a whole number >= 1"),
        ({"samples": (30, 20)}, r"samples"),
        ({"samples": (1, 5)}, r"samples"),
        ({"views": ["p4_left"]}, r"p4_left"),
        ({"workers": 0}, r"workers=0: need a whole number >= 1"),
        ({"seed": -1}, r"seed=-1"),
        ({"camera_offset": (10.0, 0.0)}, r"camera_offset.*three finite numbers"),
        ({"camera_offset": (0.0, 60.0, 0.0)}, r"elevation offset"),
    ],
)
def test_rejects_bad_arguments(tmp_path: Path, kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(DatasetError, match=message):
        write_synthetic_dataset(tmp_path / "out", **kwargs)  # type: ignore[arg-type]
    assert not (tmp_path / "out").exists()


def test_a_failure_leaves_no_half_dataset(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"n": 0}
    draw = _scene.draw_scene

    def failing_draw(*args: object) -> np.ndarray:
        calls["n"] += 1
        if calls["n"] > 40:  # well into the second trial's video
            raise RuntimeError("renderer crashed")
        return draw(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(_scene, "draw_scene", failing_draw)
    with pytest.raises(RuntimeError, match="renderer crashed"):
        write_synthetic_dataset(tmp_path / "out", trials=2, samples=SAMPLES, views=["p1_left"])
    assert calls["n"] > 40
    assert list(tmp_path.iterdir()) == []


def test_joint_angles_stay_on_one_branch_across_trials() -> None:
    """Like absolute encoders: no trial reports a wrist angle a whole turn away from the others."""
    rig = synthetic.build_rig()
    first = []
    for n in range(1, 31):
        cells = synthetic.data_cells(simulate_trial(sample_trial_params(0, n, (20, 20))), rig)
        first.append(np.concatenate([cells[0, 0][0, 0].ravel(), cells[0, 0][0, 1].ravel()]))
    spread = np.ptp(np.array(first), axis=0)  # (12,) range of each joint's first value over trials
    assert spread.max() < np.pi, spread
