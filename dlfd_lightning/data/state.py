"""The robot state a controller knows at t, and the commands around it: numpy only (no torch).

What every window's input is built from, in training (:class:`~dlfd_lightning.data.windows.WindowDataset`,
the statistics) and in the control loop (the streaming policy, one window at a time): the measured poses and
joints up to t and the commands sent up to t-1, never f[t] or later. Kept free of torch so that a deployment
that runs an exported model builds its inputs with these same functions.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dlfd_lightning.core import constants as K
from dlfd_lightning.data.dlfd.reader import Trial

__all__ = ["command_offsets", "future_samples", "last_commands", "robot_state", "sent_before", "state_fields"]


def sent_before(pose: np.ndarray, command: np.ndarray, t: np.ndarray, k: int) -> np.ndarray:
    """(R, 7) the command sent k samples before each t, f[t-k]; before the trial's start the first pose d[0]."""
    return np.where((t >= k)[:, None], command[np.maximum(t - k, 0)], pose[:1])


def last_commands(pose: np.ndarray, command: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """(T, 7) measured poses d and commands f -> the command sent before each t, f[t-1].

    At t = 0 the pose d[0] (nothing was sent yet), so the last-command baseline falls back to persistence there.
    ``rows`` picks the samples t (default: all), each at O(1) cost.
    """
    return sent_before(pose, command, np.arange(len(pose)) if rows is None else np.asarray(rows), 1)


def future_samples(t: np.ndarray, horizon: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    """The samples whose commands are the labels of each t, and whether they exist.

    Args:
        t: (...) labelled sample indices.
        horizon: labels per sample H (t .. t+H-1).
        length: samples T of the trial.

    Returns:
        ``(index, exists)``, both (..., H): past the trial's end the index is the last sample (the label
        repeated) and ``exists`` is False.
    """
    ahead = t[..., None] + np.arange(horizon)  # (..., H)
    return np.minimum(ahead, length - 1), ahead < length


def command_offsets(pose: np.ndarray, command: np.ndarray, history: int, rows: np.ndarray | None = None) -> np.ndarray:
    """The last ``history`` commands relative to the current pose: ``f[t-k] - d[t]`` for k = 1 .. history.

    Before the trial's start the command is taken as the first pose (nothing was sent yet). Relative rather
    than absolute: an offset is a few hundredths of a mm, about 1% of a pose's spread across trials, so a
    network would recover it poorly from two standardised absolute poses.

    Args:
        pose: (T, 7) measured poses d.
        command: (T, 7) commands f.
        history: commands K per row.
        rows: the samples t to compute (default: all); each row costs O(K), whatever T is.

    Returns:
        (len(rows), 7 * history) float64, the k = 1 offset first.
    """
    t = np.arange(len(pose)) if rows is None else np.asarray(rows)
    before = t[:, None] - np.arange(1, history + 1)  # (R, K) the samples t-k, all k at once
    sent = np.where((before >= 0)[..., None], command[np.maximum(before, 0)], pose[:1])  # (R, K, 7) f[t-k] or d[0]
    return (sent - pose[t][:, None]).reshape(len(t), K.POSE_DIM * history)


def state_fields(
    include_arm1: bool = False,
    include_velocity: bool = False,
    command_history: int = 0,
    include_progress: bool = False,
    include_pose: bool = True,
) -> tuple[tuple[str, int], ...]:
    """``(name, size)`` of each part of the :func:`robot_state` vector, in order.

    Arm 2's pose (7) and joints (6) unless ``include_pose`` is False; then, if asked, Arm 2's pose change
    since the previous sample (7), the offsets of its last ``command_history`` commands from its pose (7
    each), Arm 1's pose (7) and joints (6), and the task's progress: both arms' displacement since the trial's
    first sample (7 each) and the samples elapsed (1).

    Raises:
        ValueError: For a negative ``command_history`` or an empty state.
    """
    if command_history < 0:
        raise ValueError(f"command_history must be >= 0 commands, got {command_history}")
    parts = [("arm2_pose", K.POSE_DIM), ("arm2_joints", 6)] if include_pose else []
    if include_velocity:
        parts.append(("arm2_velocity", K.POSE_DIM))
    if command_history:
        parts.append((K.COMMAND_OFFSETS_FIELD, K.POSE_DIM * command_history))
    if include_arm1:
        parts += [("arm1_pose", K.POSE_DIM), ("arm1_joints", 6)]
    if include_progress:
        parts += [("arm2_displacement", K.POSE_DIM), ("arm1_displacement", K.POSE_DIM), ("elapsed_samples", 1)]
    if not parts:
        raise ValueError("the robot state is empty: keep include_pose or add another state field")
    return tuple(parts)


def robot_state(
    trial: Trial, fields: Sequence[tuple[str, int]] | None = None, rows: np.ndarray | None = None
) -> np.ndarray:
    """The state vector of every sample, laid out as ``fields`` (from :func:`state_fields`) say.

    Everything in it is known to the controller at t: measured poses and joints up to t, and the commands it
    sent up to t-1 (never f[t] or later: f[t] is the label). The fields:

    * ``arm2_pose`` (7), ``arm2_joints`` (6), ``arm1_pose`` (7), ``arm1_joints`` (6): as measured at t;
    * ``arm2_velocity`` (7): Arm 2's pose change since the previous sample (zero at the first), the quantity
      the constant-velocity baseline extrapolates. Given explicitly because a network recovers it poorly from
      two nearly equal standardised poses: a step is about 1% of a pose's spread across trials;
    * ``arm2_command_offsets`` (7 K): the last K commands f[t-1] .. f[t-K], each as its offset from the pose
      at t (see :func:`command_offsets`): what the last-command baseline builds on;
    * ``arm2_displacement``, ``arm1_displacement`` (7 each), ``elapsed_samples`` (1): both arms' pose minus
      their pose at the trial's first sample, and the samples since it: how far the insertion has come, which
      absolute poses (that differ between trials by more than a trial's motion) do not tell.

    Args:
        trial: the trial.
        fields: ``(name, size)`` of each part, in order (default: :func:`state_fields`'s, Arm 2's pose and
            joints).
        rows: the samples to compute (default: all). Each row reads only its own sample, the one before, the
            last K commands and the trial's first sample, so the streaming policy's window costs the same at
            every step of a trial, however long.

    Returns:
        (len(rows), D) float64, D the sum of the field sizes.

    Raises:
        ValueError: For a field name this function does not know.
    """
    pose = trial.arm2_pose  # (T, 7)
    t = np.arange(len(pose)) if rows is None else np.asarray(rows)  # (R,)
    columns = {
        "arm2_pose": lambda size: pose[t],
        "arm2_joints": lambda size: trial.arm2_joints[t],
        # zero at the first sample: its pose minus itself
        "arm2_velocity": lambda size: pose[t] - pose[np.maximum(t - 1, 0)],
        K.COMMAND_OFFSETS_FIELD: lambda size: command_offsets(pose, trial.arm2_next, size // K.POSE_DIM, t),
        "arm1_pose": lambda size: trial.arm1_pose[t],
        "arm1_joints": lambda size: trial.arm1_joints[t],
        "arm2_displacement": lambda size: pose[t] - pose[:1],
        "arm1_displacement": lambda size: trial.arm1_pose[t] - trial.arm1_pose[:1],
        "elapsed_samples": lambda size: t.astype(np.float64)[:, None],
    }
    chosen = state_fields() if fields is None else fields
    unknown = [name for name, _ in chosen if name not in columns]
    if unknown:
        raise ValueError(f"unknown state field(s) {unknown}; known: {list(columns)}")
    return np.concatenate([columns[name](size) for name, size in chosen], axis=1)  # (R, D)
