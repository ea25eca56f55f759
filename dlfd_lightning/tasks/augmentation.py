"""Training-time augmentation of a task's batches: frames shifted and jittered, commands offset as a servo error.

Applied by :meth:`~dlfd_lightning.tasks.base.PoseTask.augmented` to training batches on their device;
validation, test and predict batches are never augmented.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.models.augment import FrameAugment


def frame_augment(spec: DataSpec, shift: int, jitter: float) -> FrameAugment:
    """Random shifts of up to ``shift`` px, brightness and contrast jitter of up to ``jitter``, at the spec's size."""
    size = spec.image_size
    return FrameAugment((size[0], size[1]), shift, jitter)


@dataclass(frozen=True)
class CommandOffset:
    """Shift every command of a training window by one random position offset of ``std`` mm.

    On the real data the commands lead the measured pose by a servo lag, so in the training trials the lead
    grows with the speed, and a model learns "a large lead: fast motion ahead". A trial whose commands sit at a
    steady offset from a nearly still arm (validation trial 42) then gets motion it never makes. The shift is
    what a steady-state servo error does: every command the window holds (its last command, the command
    offsets in its state) and every label move together, so the correction to the command-based baselines is
    the same, and the model learns that a constant lead alone tells no motion.
    """

    std: float
    """The offset's std per position axis, mm."""
    columns: tuple[int, ...]
    """The state columns of the position of every command offset the state holds."""

    @classmethod
    def for_spec(cls, spec: DataSpec, std: float) -> CommandOffset:
        """The offset of ``std`` mm for the state layout of ``spec``.

        Raises:
            ValueError: For a negative ``std``, or a ``std`` > 0 with no command offsets in the spec's state.
        """
        if std < 0:
            raise ValueError(f"augment.command_offset must be >= 0 mm, got {std}")
        if std > 0 and K.COMMAND_OFFSETS_FIELD not in dict(spec.state_fields):
            raise ValueError(
                f"augment.command_offset={std} shifts the commands in the state, but the state has none "
                f"({[name for name, _ in spec.state_fields]}): set data.state.command_history >= 1"
            )
        position = range(K.POS_SLICE.start, K.POS_SLICE.stop)
        start, columns = 0, []
        for name, size in spec.state_fields:
            if name == K.COMMAND_OFFSETS_FIELD:
                columns += [start + k * K.POSE_DIM + i for k in range(size // K.POSE_DIM) for i in position]
            start += size
        return cls(float(std), tuple(columns))

    def __call__(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The batch with one random (B, 3) position offset added to every command it holds (a new dict)."""
        last = batch[K.LAST_COMMAND]  # (B, 7)
        offset = torch.randn(last.shape[0], 3, device=last.device, dtype=torch.float64) * self.std
        columns = list(self.columns)
        state = batch[K.STATE].clone()  # (B, N, D)
        shift = offset.repeat(1, len(columns) // 3)[:, None].to(state.dtype)  # (B, 1, 3K): each command, each step
        state[..., columns] += shift
        last, label = last.clone(), batch[K.NEXT_POSE].clone()  # (B, 7), (B, H, 7)
        last[:, K.POS_SLICE] += offset.to(last.dtype)
        label[..., K.POS_SLICE] += offset[:, None].to(label.dtype)
        return {**batch, K.STATE: state, K.LAST_COMMAND: last, K.NEXT_POSE: label}


def augment_batch(
    batch: dict[str, Tensor], frames: FrameAugment | None, commands: CommandOffset | None
) -> dict[str, Tensor]:
    """The batch with its frames and commands augmented (a new dict; the loader's stays), or the batch itself."""
    out = batch
    if frames is not None and frames.active and batch[K.IMAGES].dtype == torch.uint8:
        out = {**out, K.IMAGES: frames(batch[K.IMAGES])}
    if commands is not None and commands.std > 0:
        out = commands(out)
    return out
