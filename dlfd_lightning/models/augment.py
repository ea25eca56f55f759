"""Image augmentation on the batch's device, for training only: random shifts and brightness/contrast jitter.

Built from :mod:`torchvision.transforms.v2`. The same draw applies to every step of one window of one view (a
window is one moment seen by one camera, so its frames move together), and a fresh draw to each window and
view. Shifts pad with the edge pixels, so no black border tells the network where the shift went.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torchvision.transforms import v2


class FrameAugment(nn.Module):
    """Random shift of up to ``shift`` pixels and brightness and contrast jitter of up to ``jitter``.

    Args:
        image_size: ``(height, width)`` of the frames.
        shift: largest shift in pixels, each direction (0: none).
        jitter: brightness and contrast factors are drawn from ``[1 - jitter, 1 + jitter]`` (0: none).

    Raises:
        ValueError: For a negative shift or a jitter outside ``[0, 1)``.
    """

    def __init__(self, image_size: tuple[int, int], shift: int = 0, jitter: float = 0.0) -> None:
        super().__init__()
        if shift < 0 or not 0 <= jitter < 1:
            raise ValueError(f"augmentation needs shift >= 0 pixels and jitter in [0, 1), got {shift} and {jitter}")
        parts: list[nn.Module] = []
        if shift:
            parts.append(v2.RandomCrop(image_size, padding=shift, padding_mode="edge"))
        if jitter:
            parts.append(v2.ColorJitter(brightness=jitter, contrast=jitter))
        self.transform = v2.Compose(parts) if parts else None

    @property
    def active(self) -> bool:
        """Whether anything is augmented."""
        return self.transform is not None

    def forward(self, frames: Tensor) -> Tensor:
        """(B, N, V, C, H, W) uint8 -> the same shape and dtype, one draw per window and view."""
        if self.transform is None:
            return frames
        out = torch.empty_like(frames)
        for b in range(frames.shape[0]):
            for v in range(frames.shape[2]):
                out[b, :, v] = self.transform(frames[b, :, v])  # (N, C, H, W): v2 draws once for the leading dims
        return out
