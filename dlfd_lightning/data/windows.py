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
from dlfd_lightning.data.state import future_samples, last_commands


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
            :func:`~dlfd_lightning.data.dlfd.reader.cross_position`); zeros when not given.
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
