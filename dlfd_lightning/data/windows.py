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
from dlfd_lightning.data.dlfd import Trial


@dataclass(frozen=True)
class TrialSequence:
    """The per-sample arrays of one trial that windows are cut from.

    Attributes:
        number: trial number.
        state: (T, D) robot state.
        current_pose: (T, 7) pose of Arm 2 at t (field d).
        next_pose: (T, 7) commanded pose of Arm 2 (field f), the label.
        frames: one array per view, (T, H, W, C) uint8 frames or (T, F) float features, indexable
            lazily (memory-maps are fine and are not loaded).
    """

    number: int
    state: np.ndarray
    current_pose: np.ndarray
    next_pose: np.ndarray
    frames: Sequence[np.ndarray]

    def __post_init__(self) -> None:
        lengths = {
            len(self.state),
            len(self.current_pose),
            len(self.next_pose),
            *(len(f) for f in self.frames),
        }
        if len(lengths) != 1:
            raise ValueError(f"trial {self.number}: per-sample arrays have unequal lengths {sorted(lengths)}")

    @property
    def num_samples(self) -> int:
        """Number of samples T."""
        return len(self.state)


def robot_state(trial: Trial, include_arm1: bool = False) -> np.ndarray:
    """The state vector of every sample: Arm 2 pose (7) and joints (6), optionally then Arm 1's.

    Returns:
        (T, 13) or (T, 26) float64.
    """
    parts = [trial.arm2_pose, trial.arm2_joints]
    if include_arm1:
        parts += [trial.arm1_pose, trial.arm1_joints]
    return np.concatenate(parts, axis=1)


def state_dim(include_arm1: bool) -> int:
    """Length of :func:`robot_state` vectors."""
    return 26 if include_arm1 else 13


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
            [
                (i, t)
                for i, seq in enumerate(self.sequences)
                for t in range(0, seq.num_samples, sample_stride)
            ],
            dtype=np.int64,
        ).reshape(-1, 2)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        i, t = (int(v) for v in self.index[item])
        seq = self.sequences[i]
        steps = np.arange(t - self.window + 1, t + 1)  # (N,) may start before 0
        pad = steps < 0
        steps = np.maximum(steps, 0)  # repeat the first sample where the window starts before the trial

        frames = np.stack([view[steps] for view in seq.frames], axis=1)  # (N, V, H, W, C) or (N, V, F)
        images = torch.from_numpy(frames)
        if images.ndim == 5:
            images = images.permute(0, 1, 4, 2, 3).contiguous()  # (N, V, C, H, W)
        if self.blank_images:
            images = torch.zeros_like(images)
        return {
            K.IMAGES: images,
            K.STATE: torch.from_numpy(seq.state[steps]).float(),  # (N, D)
            K.CALIBRATION: self.calibration,  # (V, C)
            K.PAD_MASK: torch.from_numpy(pad),  # (N,)
            K.CURRENT_POSE: torch.from_numpy(seq.current_pose[t]),  # (7,) float64: mm-level deltas
            K.PREVIOUS_POSE: torch.from_numpy(seq.current_pose[max(t - 1, 0)]),  # (7,)
            K.NEXT_POSE: torch.from_numpy(seq.next_pose[t]),  # (7,)
            K.TRIAL: torch.tensor(seq.number),
            K.TIME: torch.tensor(t),
        }
