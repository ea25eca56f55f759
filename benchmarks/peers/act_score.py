"""The package's side of the ACT comparison: ACT's chunks as the package's poses, scored on the package's windows.

ACT predicts a chunk for every frame of an exported trial; :func:`act_poses` gives window (trial, t) frame t's
chunk in poses (:func:`dlfd_lightning.apps.lerobot.actions.chunk_poses`: a chunk of changes summed onto the last
command sent ``f[t-1]``), and :func:`ensembled_poses` LeRobot's temporal ensembling over the chunks of the frames
seen up to t. :func:`score` and :func:`versus` give per step the change against ``last_command`` with its paired
interval over trials, the worst trial and the trials won, and the package against the best peer.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dlfd_lightning.apps.lerobot.actions import causal_ensemble, chunk_bases, chunk_poses
from dlfd_lightning.data.dlfd.reader import read_trial
from dlfd_lightning.evaluation.out_of_fold import Predictions, bootstrap_ratio, trial_sums

REFERENCE = "last_command"
STEPS = (1, 5, 10, 25)
BASELINES = ("last_command", "constant_velocity", "persistence")

Kinematics = Mapping[int, tuple[np.ndarray, np.ndarray]]
"""Trial -> its measured poses d (T, 7) and commands f (T, 7): what a chunk of a form is added to."""


def kinematics(root: Path, trials: Sequence[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Each trial's measured poses d and commands f, read from the d-lfd folder ``root`` (robot data alone)."""
    found = {}
    for number in trials:
        trial = read_trial(root, int(number))
        found[int(number)] = (trial.arm2_pose, trial.arm2_next)
    return found


def read_chunks(path: Path, trials: Sequence[int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Trial -> (frames (M,), chunks (M, H, 7)) of an ``act_predict`` file; episode e is ``trials[e]``."""
    with np.load(path) as z:
        episode, frame, chunk = z["episode"], z["frame"], z["chunk"]  # (M,), (M,), (M, H, 7)
    out = {}
    for e in np.unique(episode):
        if e >= len(trials):
            raise SystemExit(f"{path}: episode {e} of {len(trials)} exported trials: the chunks of another export")
        keep = episode == e
        order = np.argsort(frame[keep])
        out[int(trials[int(e)])] = (frame[keep][order], chunk[keep][order])
    return out


def _trial_poses(chunks: np.ndarray, frames: np.ndarray, kin: tuple[np.ndarray, np.ndarray], action: str) -> np.ndarray:
    """(M, H, 7) a trial's chunks in poses."""
    last_sent, start = chunk_bases(kin[0], kin[1], frames)
    return chunk_poses(chunks, action, last_sent, start)


def act_poses(
    path: Path, pred: Predictions, trials: Sequence[int], action: str, kin: Kinematics, ensemble: bool = False
) -> np.ndarray:
    """(N, H, 7) ACT's poses of ``pred``'s windows: window (trial, t) takes frame t's chunk (or its ensemble).

    Args:
        path: the ``act_predict`` chunks of the export of ``trials`` (episode e is ``trials[e]``).
        pred: the package's windows and labels.
        trials: the exported trials, in their episode order.
        action: the chunks' form (``export lerobot --action``).
        kin: each trial's measured poses and commands (:func:`kinematics`).
        ensemble: LeRobot's temporal ensembling over the chunks of frames 0 .. t (then every frame of a trial
            must have its chunk).

    Raises:
        SystemExit: In one line, when a window has no chunk or the chunks are shorter than the horizon.
    """
    table = read_chunks(path, trials)
    horizon = pred.true.shape[1]
    out = np.empty_like(pred.true)
    for number in np.unique(pred.trial):
        rows = np.flatnonzero(pred.trial == number)
        frames, chunks = table.get(int(number), (np.zeros(0, np.int64), np.zeros((0, horizon, 7))))
        wanted = pred.t[rows]
        position = np.searchsorted(frames, wanted)
        found = (position < len(frames)) & (frames[np.minimum(position, len(frames) - 1)] == wanted)
        if len(frames) == 0 or not found.all():
            t = int(wanted[~found][0]) if len(frames) else int(wanted[0])
            raise SystemExit(f"{path}: no chunk for trial {number} t {t}: rerun act.py to predict the export again")
        if chunks.shape[1] < horizon:
            raise SystemExit(f"{path}: chunks of {chunks.shape[1]} steps; the windows' horizon is {horizon}")
        poses = _trial_poses(chunks[:, :horizon], frames, kin[int(number)], action)  # (M, H, 7)
        if ensemble:
            if not np.array_equal(frames, np.arange(len(frames))):
                raise SystemExit(f"{path}: trial {number}'s chunks skip frames; the ensemble needs every frame")
            poses = causal_ensemble(poses)
        out[rows] = poses[position]
    return out


def score(pred: Predictions, names: Sequence[str]) -> list[dict[str, Any]]:
    """Per predictor and step: mean error, change against ``last_command``, its interval, worst trial, won."""
    sums = {}
    for name in [*names, *BASELINES]:
        trials, sums[name], counts = trial_sums(pred, name)
    ref = sums[REFERENCE]
    records = []
    for name, total in sums.items():
        low, high = bootstrap_ratio(total, ref)
        per_trial = total / ref - 1.0  # (T, H)
        for step in STEPS:
            h = step - 1
            worst = int(np.argmax(per_trial[:, h]))
            records.append({
                "predictor": name, "step": step, "error_mm": float(total[:, h].sum() / counts[:, h].sum()),
                "change": float(total[:, h].sum() / ref[:, h].sum() - 1.0), "ci_low": float(low[h] - 1.0),
                "ci_high": float(high[h] - 1.0), "worst_change": float(per_trial[worst, h]),
                "worst_trial": int(trials[worst]), "won": float(np.mean(per_trial[:, h] < 0)),
            })  # fmt: skip
    return records


def versus(pred: Predictions, package: str, peers: Sequence[str]) -> list[dict[str, Any]]:
    """Per step: ``package``'s pooled error over the best peer's (its paired interval), and the trials it loses."""
    trials, ours, _ = trial_sums(pred, package)
    theirs = {name: trial_sums(pred, name)[1] for name in peers}
    records = []
    for step in STEPS:
        h = step - 1
        best = min(theirs, key=lambda name: theirs[name][:, h].sum())
        low, high = bootstrap_ratio(ours, theirs[best])
        records.append({
            "package": package, "step": step, "best_peer": best,
            "change": float(ours[:, h].sum() / theirs[best][:, h].sum() - 1.0), "ci_low": float(low[h] - 1.0),
            "ci_high": float(high[h] - 1.0), "peer_wins": [int(t) for t in trials[theirs[best][:, h] < ours[:, h]]],
        })  # fmt: skip
    return records


def mean_error(pred: Predictions, name: str) -> float:
    """The mean position error (mm) of ``name`` over every label of every step: the checkpoint's criterion."""
    _, total, counts = trial_sums(pred, name)
    return float(total.sum() / counts.sum())
