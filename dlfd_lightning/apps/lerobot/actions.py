"""The action forms of a LeRobot export, both ways: a trial's action columns, and a policy's chunks back to poses.

``export lerobot --action`` writes Arm 2's command f in one of :data:`ACTIONS` forms; a LeRobot policy trained on
the export answers chunks of that form. :func:`action_columns` writes a trial's actions, :func:`chunk_poses`
turns chunks back into the package's commanded poses, so that a peer is scored on the package's labels:

* ``command``: ``a[t] = f[t]``, the commanded pose itself;
* ``command_change``: ``a[t] = f[t] - f[t-1]`` (``f[-1]`` the first pose, as the last-command baseline takes
  it). A chunk of frame t, ``a[t] .. a[t+H-1]``, is summed onto the last command sent, ``f[t-1]``: its step h
  is ``f[t-1] + a[t] + .. + a[t+h-1] = f[t+h-1]``;
* ``command_from_start``: ``a[t] = f[t] - d[0]``, the commanded pose relative to the trial's first measured pose,
  as the package's state sees a trial (its progress, not the absolute poses that drift between trials); a chunk is
  added to ``d[0]``.

:func:`causal_ensemble` is LeRobot's temporal ensembling of ACT's chunks, restricted to the chunks of frames
already seen: what a controller can run. numpy alone.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from dlfd_lightning.data.state import last_commands

__all__ = ["ACTIONS", "ENSEMBLE_COEFFICIENT", "action_columns", "causal_ensemble", "chunk_bases", "chunk_poses"]

ACTIONS: Final = ("command", "command_change", "command_from_start")
ENSEMBLE_COEFFICIENT: Final = 0.01
"""LeRobot's ``temporal_ensemble_coeff`` for ACT (the ACT paper's m): weight ``exp(-m i)``, i = 0 the oldest."""


def _check_action(action: str) -> None:
    if action not in ACTIONS:
        raise ValueError(f"action must be one of {list(ACTIONS)}, got {action!r}")


def action_columns(pose: np.ndarray, command: np.ndarray, action: str) -> np.ndarray:
    """(T, 7) a trial's actions in form ``action`` from its measured poses d (T, 7) and commands f (T, 7)."""
    _check_action(action)
    if action == "command_change":
        return command - last_commands(pose, command)  # f[t] - f[t-1]
    if action == "command_from_start":
        return command - pose[:1]  # f[t] - d[0]
    return command.copy()


def chunk_bases(pose: np.ndarray, command: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What a chunk of frame t is added to: ``(f[t-1], d[0])``, each (R, 7), for the frames ``t`` (R,) of a trial."""
    t = np.asarray(t, dtype=np.int64)
    return last_commands(pose, command, t), np.repeat(pose[:1], len(t), axis=0)


def chunk_poses(chunk: np.ndarray, action: str, last_sent: np.ndarray, start: np.ndarray) -> np.ndarray:
    """(N, H, 7) the commanded poses of chunks (N, H, 7) of form ``action``.

    Args:
        chunk: each window's chunk, step 1 first.
        action: the chunks' form, one of :data:`ACTIONS`.
        last_sent: (N, 7) the command sent before each window's frame, ``f[t-1]`` (:func:`chunk_bases`).
        start: (N, 7) the trial's first measured pose ``d[0]`` of each window.
    """
    _check_action(action)
    if action == "command_change":
        return last_sent[:, None, :] + np.cumsum(chunk, axis=1)  # step h: f[t-1] + a[t] + .. + a[t+h-1]
    if action == "command_from_start":
        return start[:, None, :] + chunk
    return np.array(chunk, dtype=np.float64)


def causal_ensemble(poses: np.ndarray, coefficient: float = ENSEMBLE_COEFFICIENT) -> np.ndarray:
    """(T, H, 7) each frame's forecast of one trial, every step averaged over the chunks already seen.

    ``poses[s, j]`` is frame s's chunk, in poses, for frame ``s + j``. The forecast of frame t for step h (frame
    ``t + h - 1``) averages every ``poses[s, t + h - 1 - s]`` with ``s <= t`` (no later frame's chunk) and
    ``t + h - 1 - s < H``, weighted ``exp(-coefficient * i)`` with i = 0 the oldest, as LeRobot's
    ``ACTTemporalEnsembler`` weighs the actions it executes. Step 1 is LeRobot's ensembled action; later steps
    extend its rule to the rest of the forecast.

    Args:
        poses: (T, H, 7) the chunks of a trial's consecutive frames 0 .. T-1, in poses (:func:`chunk_poses`).
        coefficient: LeRobot's ``temporal_ensemble_coeff``.
    """
    frames, horizon = poses.shape[:2]
    out = np.empty_like(poses)
    for h in range(horizon):
        total = np.zeros((frames, poses.shape[2]))
        weight = np.zeros(frames)
        # the chunk of frame s = t - k forecasts frame t + h at its index h + k; k from the oldest to the newest
        oldest = horizon - 1 - h
        for i, k in enumerate(range(oldest, -1, -1)):
            t = np.arange(k, frames)  # frames whose chunk k samples back exists
            w = np.exp(-coefficient * i)
            total[t] += w * poses[t - k, h + k]
            weight[t] += w
        out[:, h] = total / weight[:, None]
    return out
