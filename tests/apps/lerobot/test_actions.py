"""A LeRobot policy's chunks back into the package's poses: perfect chunks give the labels, bases are f[t-1] and d[0].

The ACT comparison (``benchmarks/peers``) turns ACT's chunks into poses with these functions; an off-by-one in the
base (the last-command baseline's ``f[t-1] + d[t] - d[t-1]`` instead of the command sent ``f[t-1]``) added one
measured step of motion to every forecast there once, so the tests feed chunks built from the true labels
through the export's own columns and the benchmark's own code, and get zero error back.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from dlfd_lightning.apps.lerobot.actions import (
    ACTIONS,
    ENSEMBLE_COEFFICIENT,
    action_columns,
    causal_ensemble,
    chunk_bases,
    chunk_poses,
)
from dlfd_lightning.apps.lerobot.export import export_dlfd, state_history
from dlfd_lightning.core.constants import POS_SLICE
from dlfd_lightning.data.dlfd.reader import read_trial
from dlfd_lightning.data.state import future_samples, last_commands
from dlfd_lightning.evaluation.out_of_fold import Predictions

HORIZON = 25
PEERS = Path(__file__).resolve().parents[3] / "benchmarks" / "peers"


def _future(actions: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every frame's perfect chunk (T, H, 7) of ``actions``, the labels' rows (T, H) and mask (T, H)."""
    t = np.arange(len(actions))
    ahead, mask = future_samples(t, horizon, len(actions))  # (T, H) rows clipped to the trial
    return actions[ahead], ahead, mask


def _position_error(poses: np.ndarray, true: np.ndarray) -> np.ndarray:
    return np.linalg.norm(poses[..., POS_SLICE] - true[..., POS_SLICE], axis=-1)


@pytest.mark.real_data
@pytest.mark.parametrize("action", ACTIONS)
def test_a_perfect_chunk_of_a_real_trial_gives_its_labels_exactly(real_root: Path, action: str) -> None:
    trial = read_trial(real_root, 46)
    pose, command = trial.arm2_pose, trial.arm2_next
    chunk, ahead, mask = _future(action_columns(pose, command, action), HORIZON)
    last_sent, start = chunk_bases(pose, command, np.arange(len(pose)))
    poses = chunk_poses(chunk, action, last_sent, start)  # (T, H, 7)
    # a chunk that runs past the trial's end repeats its last action: only the labels that exist count
    error = _position_error(poses, command[ahead])[mask]
    assert error.max() <= 1e-6  # mm
    np.testing.assert_allclose(poses[mask], command[ahead][mask], rtol=0, atol=1e-9)


def test_the_bases_are_the_command_sent_before_t_and_the_first_pose(tiny_root: Path) -> None:
    trial = read_trial(tiny_root, 2)
    pose, command = trial.arm2_pose, trial.arm2_next
    t = np.array([0, 1, 7])
    last_sent, start = chunk_bases(pose, command, t)
    np.testing.assert_array_equal(last_sent, np.stack([pose[0], command[0], command[6]]))
    np.testing.assert_array_equal(start, np.repeat(pose[:1], 3, axis=0))


def test_a_zero_change_chunk_holds_the_last_command_sent_not_the_baseline(tiny_root: Path) -> None:
    trial = read_trial(tiny_root, 3)
    pose, command = trial.arm2_pose, trial.arm2_next
    t = np.arange(1, len(pose))
    last_sent, start = chunk_bases(pose, command, t)
    poses = chunk_poses(np.zeros((len(t), HORIZON, 7)), "command_change", last_sent, start)
    ahead, _ = future_samples(t, HORIZON, len(pose))
    expected = np.linalg.norm(command[ahead][..., POS_SLICE] - command[t - 1][:, None, POS_SLICE], axis=-1)
    np.testing.assert_allclose(_position_error(poses, command[ahead]), expected, rtol=0, atol=1e-12)
    # the last-command baseline's step-1 forecast carries the measured step d[t] - d[t-1]: a chunk summed onto it
    # would be off by that step, which the arm takes on this synthetic trial
    baseline = last_commands(pose, command, t) + pose[t] - pose[t - 1]
    assert np.abs(baseline - poses[:, 0]).max() > 1e-3


def test_the_causal_ensemble_of_perfect_chunks_is_the_labels(tiny_root: Path) -> None:
    trial = read_trial(tiny_root, 4)
    pose, command = trial.arm2_pose, trial.arm2_next
    chunk, ahead, mask = _future(action_columns(pose, command, "command_change"), 5)
    last_sent, start = chunk_bases(pose, command, np.arange(len(pose)))
    ensembled = causal_ensemble(chunk_poses(chunk, "command_change", last_sent, start))
    np.testing.assert_allclose(ensembled[mask], command[ahead][mask], rtol=0, atol=1e-9)


def test_the_causal_ensemble_weighs_the_oldest_chunk_most_and_sees_no_later_frame() -> None:
    frames, horizon = 6, 3
    poses = np.zeros((frames, horizon, 7))
    poses[:, :, 4] = np.arange(frames)[:, None] * 10.0  # frame s's chunk says 10 s for every frame it forecasts
    out = causal_ensemble(poses)
    w = np.exp(-ENSEMBLE_COEFFICIENT * np.arange(3))  # oldest first, as LeRobot's ACTTemporalEnsembler
    # frame 4, step 1: the chunks of frames 2, 3 and 4 all forecast frame 4
    assert out[4, 0, 4] == pytest.approx((w @ np.array([20.0, 30.0, 40.0])) / w.sum())
    # frame 4, step 3 (frame 6): only frame 4's own chunk reaches it
    assert out[4, 2, 4] == pytest.approx(40.0)
    changed = poses.copy()
    changed[5] += 100.0
    np.testing.assert_array_equal(causal_ensemble(changed)[:5], out[:5])  # frame 5's chunk is not seen before it


def test_the_state_history_is_oldest_first_and_pads_with_the_first_sample() -> None:
    observed = np.arange(12.0).reshape(4, 3)  # (T, D)
    history = state_history(observed, 3)  # (T, 9)
    np.testing.assert_array_equal(history[0], np.tile(observed[0], 3))
    np.testing.assert_array_equal(history[3], observed[1:4].reshape(-1))


def _read_column(dataset: Path, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    table = pq.read_table(dataset / "data" / "chunk-000" / "file-000.parquet")
    values = np.array(table.column(key).to_pylist(), dtype=np.float64)
    return (
        np.array(table.column("episode_index").to_pylist()),
        np.array(table.column("frame_index").to_pylist()),
        values,
    )


@pytest.mark.parametrize(
    ("state", "action"), [("commands", "command_change"), ("commands_start", "command_from_start")]
)
def test_perfect_chunks_of_an_export_score_zero_through_the_benchmark(
    tiny_root: Path, tmp_path: Path, state: str, action: str
) -> None:
    trials = [2, 5]
    dataset = export_dlfd(tiny_root, tmp_path / "export", views=[], trials=trials, state=state, action=action,
                          history=4, progress=False)  # fmt: skip
    episode, frame, actions = _read_column(dataset, "action")
    _, _, history = _read_column(dataset, "observation.environment_state")
    assert history.shape[1] == 4 * (28 if state == "commands" else 35)
    # a perfect chunk per frame, from the export's own action column
    chunks, parts, kin = [], [], {}
    for e, number in enumerate(trials):
        trial = read_trial(tiny_root, number)
        kin[number] = (trial.arm2_pose, trial.arm2_next)
        mine = actions[episode == e]
        chunk, ahead, mask = _future(mine, HORIZON)
        chunks.append(chunk)
        t = np.arange(len(mine))
        true = trial.arm2_next[ahead]
        parts.append((np.full(len(t), number), t, true, mask))
    path = tmp_path / "chunks.npz"
    np.savez(path, episode=episode, frame=frame, chunk=np.concatenate(chunks))
    trial_col, t_col, true, mask = (np.concatenate([p[i] for p in parts]) for i in range(4))
    pred = Predictions(trial_col, t_col, true, mask, {})
    act_score = _peer_module("act_score")
    poses = act_score.act_poses(path, pred, trials, action, kin)
    assert _position_error(poses, true)[mask].max() <= 1e-6
    ensembled = act_score.act_poses(path, pred, trials, action, kin, ensemble=True)
    assert _position_error(ensembled, true)[mask].max() <= 1e-6
    # a window with no chunk is one line naming the file
    np.savez(path, episode=episode[1:], frame=frame[1:], chunk=np.concatenate(chunks)[1:])
    with pytest.raises(SystemExit, match=r"chunks.npz: no chunk for trial 2 t 0"):
        act_score.act_poses(path, pred, trials, action, kin)


def _peer_module(name: str):  # type: ignore[no-untyped-def]
    sys.path.insert(0, str(PEERS))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(str(PEERS))


def test_a_venv_of_another_lerobot_stops_the_benchmark_in_one_line(tmp_path: Path) -> None:
    act_runs = _peer_module("act_runs")
    venv = tmp_path / "venv"
    venv.mkdir()
    (venv / "lerobot-installed").write_text("lerobot==0.3.2\n")
    with pytest.raises(SystemExit, match=r"holds lerobot==0.3.2; this benchmark measures lerobot==0.4.4: pass a new"):
        act_runs.ensure_venv(venv)
    (venv / "lerobot-installed").write_text(act_runs.LEROBOT + "\n")
    assert act_runs.ensure_venv(venv) == venv / "bin" / "python"
