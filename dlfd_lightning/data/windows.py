"""Windows of the N past steps of a trial, as dict samples for a DataLoader.

Item ``(trial, t)`` holds the samples ``t-N+1 .. t`` of one trial and the labels of ``t .. t+H-1`` (the
commands of the next H steps): no frame after ``t`` and no command from ``t`` on enters the input, and a window
never reaches into another trial. Where it would start before the trial, the first sample is repeated and the
pad mask marks those steps; where the labels would run past the trial's end, the last one is repeated and the
target mask marks those that exist.

Values are raw (physical units, uint8 pixels): normalisation lives in the model, next to the statistics
that its checkpoint carries, so a checkpoint can never meet data normalised with other statistics.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from dlfd_lightning.core import constants as K
from dlfd_lightning.data.reader import Trial


@dataclass(frozen=True)
class TrialSequence:
    """The per-sample arrays of one trial that windows are cut from.

    Attributes:
        number: trial number.
        state: (T, D) robot state.
        current_pose: (T, 7) pose of Arm 2 at t (field d).
        next_pose: (T, 7) commanded pose of Arm 2 (field f), the label.
        frames: one array per view, (T, C, H, W) uint8 frames or (T, F) float features, indexable
            lazily (memory-maps are fine and are not loaded).
        cross: (T, V, 2) red-cross position in each view, x and y in [-1, 1] (see
            :func:`~dlfd_lightning.data.reader.cross_position`); zeros when not given.
    """

    number: int
    state: np.ndarray
    current_pose: np.ndarray
    next_pose: np.ndarray
    frames: Sequence[np.ndarray]
    cross: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.cross is not None and self.cross.shape[1:] != (len(self.frames), 2):
            raise ValueError(
                f"trial {self.number}: cross must be (T, {len(self.frames)}, 2) for {len(self.frames)} views, "
                f"got {self.cross.shape}"
            )
        lengths = {
            len(self.state),
            len(self.current_pose),
            len(self.next_pose),
            *(len(f) for f in self.frames),
            *([len(self.cross)] if self.cross is not None else []),
        }
        if len(lengths) != 1:
            raise ValueError(f"trial {self.number}: per-sample arrays have unequal lengths {sorted(lengths)}")

    @property
    def num_samples(self) -> int:
        """Number of samples T."""
        return len(self.state)


def last_commands(pose: np.ndarray, command: np.ndarray) -> np.ndarray:
    """(T, 7) measured poses d and commands f -> (T, 7) the command sent before each t, f[t-1].

    At t = 0 the pose d[0] (nothing was sent yet), so the last-command baseline falls back to persistence there.
    """
    return np.concatenate([pose[:1], command[:-1]])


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
    offsets = []
    for k in range(1, history + 1):
        sent = np.where((t >= k)[:, None], command[np.maximum(t - k, 0)], pose[:1])  # (R, 7) f[t-k], d[0] before
        offsets.append(sent - pose[t])
    return np.concatenate(offsets, axis=1) if offsets else np.zeros((len(t), 0))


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


class WindowDataset(Dataset[dict[str, torch.Tensor]]):
    """Windows of N steps over a set of trials.

    Args:
        sequences: the trials.
        calibration: (V, C) calibration of the views, in the order of each sequence's frames.
        window: number of steps N per window.
        sample_stride: label every ``sample_stride``-th sample (windows stay contiguous; this only thins
            the items, e.g. to fit a CPU budget).
        blank_images: serve zero images of the same shape (the ablation that shows what images add).
        horizon: future commands H in the target (``f[t] .. f[t+H-1]``; 1: the next command).
    """

    def __init__(
        self,
        sequences: Sequence[TrialSequence],
        calibration: np.ndarray,
        window: int = 1,
        sample_stride: int = 1,
        blank_images: bool = False,
        horizon: int = 1,
    ) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1 step, got {window}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1 step, got {horizon}")
        if sample_stride < 1:
            raise ValueError(f"sample_stride must be >= 1, got {sample_stride}")
        self.sequences = list(sequences)
        self.calibration = torch.as_tensor(calibration, dtype=torch.float32)  # (V, C)
        self.window = window
        self.horizon = horizon
        self.blank_images = blank_images
        # the command sent before each sample, per trial (T, 7): a label shifted by one, kept beside them
        self._last_commands = [last_commands(seq.current_pose, seq.next_pose) for seq in self.sequences]
        # (item, 2): the sequence position and the labelled sample t of every item
        self.index = np.array(
            [(i, t) for i, seq in enumerate(self.sequences) for t in range(0, seq.num_samples, sample_stride)],
            dtype=np.int64,
        ).reshape(-1, 2)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        return {key: value[0] for key, value in self.__getitems__([item]).items()}

    def __getitems__(self, items: Sequence[int]) -> dict[str, torch.Tensor]:
        """A whole batch at once (the DataLoader calls this when it exists; see :func:`collate_windows`).

        Fetching a batch in one go copies each frame once, straight from the memory-map into the batch, and
        vectorises the rest; per-item fetching and stacking would copy every frame three times.
        """
        index = self.index[np.asarray(items, dtype=np.int64)]  # (B, 2)
        b, n = len(index), self.window
        steps = index[:, 1:2] + np.arange(1 - n, 1)  # (B, N), may start before 0
        pad = steps < 0
        steps = np.maximum(steps, 0)  # repeat the first sample where the window starts before the trial

        first = self.sequences[int(index[0, 0])].frames
        images = np.empty((b, n, len(first), *first[0].shape[1:]), dtype=first[0].dtype)  # (B, N, V, ...)
        state = np.empty((b, n, self.sequences[0].state.shape[1]), dtype=np.float32)  # (B, N, D)
        poses = np.empty((3, b, 7), dtype=np.float64)  # current, previous, last command
        target = np.empty((b, self.horizon, 7), dtype=np.float64)  # (B, H, 7): f[t .. t+H-1]
        target_mask = np.empty((b, self.horizon), dtype=bool)  # (B, H)
        cross = np.zeros((b, len(first), 2), dtype=np.float32)  # (B, V, 2)
        for i, (seq_pos, t) in enumerate(index):
            seq = self.sequences[int(seq_pos)]
            # an unpadded window is a slice: copied once, straight from the memory-map into the batch
            rows = slice(t - n + 1, t + 1) if not pad[i, 0] else steps[i]
            if not self.blank_images:
                for v, view in enumerate(seq.frames):
                    images[i, :, v] = view[rows]
            state[i] = seq.state[steps[i]]
            sent = self._last_commands[int(seq_pos)][t]
            poses[:, i] = seq.current_pose[t], seq.current_pose[max(t - 1, 0)], sent
            ahead, target_mask[i] = future_samples(np.array(t), self.horizon, seq.num_samples)  # (H,), (H,)
            target[i] = seq.next_pose[ahead]
            if seq.cross is not None:
                cross[i] = seq.cross[t]
        if self.blank_images:
            images.fill(0)
        return {
            K.IMAGES: torch.from_numpy(images),  # (B, N, V, C, H, W) uint8 or (B, N, V, F) features
            K.STATE: torch.from_numpy(state),  # (B, N, D)
            K.CALIBRATION: self.calibration.expand(b, -1, -1),  # (B, V, C)
            K.PAD_MASK: torch.from_numpy(pad),  # (B, N)
            K.CURRENT_POSE: torch.from_numpy(poses[0]),  # (B, 7) float64: deltas are hundredths of a mm
            K.PREVIOUS_POSE: torch.from_numpy(poses[1]),  # (B, 7)
            K.LAST_COMMAND: torch.from_numpy(poses[2]),  # (B, 7)
            K.NEXT_POSE: torch.from_numpy(target),  # (B, H, 7)
            K.TARGET_MASK: torch.from_numpy(target_mask),  # (B, H)
            K.CROSS: torch.from_numpy(cross),  # (B, V, 2)
            K.TRIAL: torch.from_numpy(np.array([self.sequences[int(p)].number for p in index[:, 0]])),  # (B,)
            K.TIME: torch.from_numpy(index[:, 1].copy()),  # (B,)
        }


def collate_windows(batch: dict[str, torch.Tensor] | list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """DataLoader ``collate_fn`` for :class:`WindowDataset`: its batches arrive already collated."""
    if isinstance(batch, dict):
        return batch
    return {key: torch.stack([item[key] for item in batch]) for key in batch[0]}
