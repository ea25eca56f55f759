"""Windows of the N past steps of a trial, as dict samples for a DataLoader.

Item ``(trial, t)`` holds the samples ``t-N+1 .. t`` of one trial and the label of ``t``: no frame after the
labelled one enters the input, and a window never reaches into another trial. Where it would start before
the trial, the first sample is repeated and the pad mask marks those steps.

Values are raw (physical units, uint8 pixels): normalisation lives in the model, next to the statistics
that its checkpoint carries, so a checkpoint can never meet data normalised with other statistics.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from dlfd_lightning import constants as K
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


def state_fields(include_arm1: bool = False, include_velocity: bool = False) -> tuple[tuple[str, int], ...]:
    """``(name, size)`` of each part of the :func:`robot_state` vector, in order.

    Arm 2's pose (7) and joints (6); then, if asked, Arm 2's pose change since the previous sample (7) and
    Arm 1's pose (7) and joints (6).
    """
    parts = [("arm2_pose", K.POSE_DIM), ("arm2_joints", 6)]
    if include_velocity:
        parts.append(("arm2_velocity", K.POSE_DIM))
    if include_arm1:
        parts += [("arm1_pose", K.POSE_DIM), ("arm1_joints", 6)]
    return tuple(parts)


def robot_state(trial: Trial, include_arm1: bool = False, include_velocity: bool = False) -> np.ndarray:
    """The state vector of every sample, laid out as :func:`state_fields` says.

    Args:
        trial: the trial.
        include_arm1: then Arm 1's pose (7) and joints (6).
        include_velocity: then Arm 2's pose change since the previous sample (7; zero at the first sample),
            the quantity the constant-velocity baseline extrapolates. Given explicitly because a network
            recovers it poorly from two nearly equal standardised poses: a step is about 1% of a pose's
            spread across trials.

    Returns:
        (T, D) float64, D the sum of the :func:`state_fields` sizes.
    """
    pose = trial.arm2_pose  # (T, 7)
    columns = {
        "arm2_pose": pose,
        "arm2_joints": trial.arm2_joints,
        "arm2_velocity": np.concatenate([np.zeros((1, pose.shape[1])), np.diff(pose, axis=0)]),  # (T, 7)
        "arm1_pose": trial.arm1_pose,
        "arm1_joints": trial.arm1_joints,
    }
    return np.concatenate([columns[name] for name, _ in state_fields(include_arm1, include_velocity)], axis=1)


class WindowDataset(Dataset[dict[str, torch.Tensor]]):
    """Windows of N steps over a set of trials.

    Args:
        sequences: the trials.
        calibration: (V, C) calibration of the views, in the order of each sequence's frames.
        window: number of steps N per window.
        sample_stride: label every ``sample_stride``-th sample (windows stay contiguous; this only thins
            the items, e.g. to fit a CPU budget).
        blank_images: serve zero images of the same shape (the ablation that shows what images add).
    """

    def __init__(
        self,
        sequences: Sequence[TrialSequence],
        calibration: np.ndarray,
        window: int = 1,
        sample_stride: int = 1,
        blank_images: bool = False,
    ) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1 step, got {window}")
        if sample_stride < 1:
            raise ValueError(f"sample_stride must be >= 1, got {sample_stride}")
        self.sequences = list(sequences)
        self.calibration = torch.as_tensor(calibration, dtype=torch.float32)  # (V, C)
        self.window = window
        self.blank_images = blank_images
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
        poses = np.empty((3, b, 7), dtype=np.float64)  # current, previous, next
        cross = np.zeros((b, len(first), 2), dtype=np.float32)  # (B, V, 2)
        for i, (seq_pos, t) in enumerate(index):
            seq = self.sequences[int(seq_pos)]
            # an unpadded window is a slice: copied once, straight from the memory-map into the batch
            rows = slice(t - n + 1, t + 1) if not pad[i, 0] else steps[i]
            if not self.blank_images:
                for v, view in enumerate(seq.frames):
                    images[i, :, v] = view[rows]
            state[i] = seq.state[steps[i]]
            poses[:, i] = seq.current_pose[t], seq.current_pose[max(t - 1, 0)], seq.next_pose[t]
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
            K.NEXT_POSE: torch.from_numpy(poses[2]),  # (B, 7)
            K.CROSS: torch.from_numpy(cross),  # (B, V, 2)
            K.TRIAL: torch.from_numpy(np.array([self.sequences[int(p)].number for p in index[:, 0]])),  # (B,)
            K.TIME: torch.from_numpy(index[:, 1].copy()),  # (B,)
        }


def collate_windows(batch: dict[str, torch.Tensor] | list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """DataLoader ``collate_fn`` for :class:`WindowDataset`: its batches arrive already collated."""
    if isinstance(batch, dict):
        return batch
    return {key: torch.stack([item[key] for item in batch]) for key in batch[0]}
