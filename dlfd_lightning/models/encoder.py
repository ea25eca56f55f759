"""The OBS/FEX stage: a CNN per camera frame, shared by all views or one per view, and its frozen form.

:class:`ViewEncoder` is the trainable part of a task; :class:`FrozenEncoder` wraps a trained one as the
``encode(frames, view)`` function the feature cache calls (eval mode, no gradients, batched, on a device).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.models.backbones import build_backbone

__all__ = ["PIXEL_MEAN", "PIXEL_STD", "FrozenEncoder", "ViewEncoder", "pixels_to_input"]

# uint8 pixels are mapped to roughly zero mean, unit spread; per-dataset statistics would tie a checkpoint
# to one camera set-up, and BatchNorm in the encoders absorbs the rest.
PIXEL_MEAN = 0.5
PIXEL_STD = 0.25


def pixels_to_input(images: Tensor) -> Tensor:
    """uint8 pixels -> the float input every encoder is trained on; float inputs pass through unchanged."""
    if images.dtype == torch.uint8:
        return (images.float() / 255.0 - PIXEL_MEAN) / PIXEL_STD
    return images.float()


class ViewEncoder(nn.Module):
    """Encode every frame of every view: one backbone shared by all views, or one per view.

    Args:
        num_views: V.
        in_chans: image channels.
        backbone: a built-in backbone name or a timm model name.
        backbone_kwargs: passed to the backbone's constructor.
        shared: one backbone for all views (default) or one per view.
    """

    def __init__(
        self,
        num_views: int,
        in_chans: int,
        backbone: str,
        backbone_kwargs: Mapping[str, Any] | None = None,
        shared: bool = True,
    ) -> None:
        super().__init__()
        kwargs = dict(backbone_kwargs or {})
        count = 1 if shared else num_views
        self.backbones = nn.ModuleList(build_backbone(backbone, in_chans=in_chans, **kwargs) for _ in range(count))
        self.num_views = num_views
        self.features_per_view: int = int(self.backbones[0].num_features)  # type: ignore[arg-type]
        self.out_features = self.features_per_view * num_views

    def forward(self, images: Tensor) -> Tensor:
        """(B, N, V, C, H, W) uint8 or float -> (B, N, V * F) float features."""
        b, n, v = images.shape[:3]
        x = pixels_to_input(images)
        if len(self.backbones) == 1:
            feats = self.backbones[0](x.flatten(0, 2))  # (B*N*V, F)
            return feats.reshape(b, n, v * self.features_per_view)
        per_view = [enc(x[:, :, i].flatten(0, 1)) for i, enc in enumerate(self.backbones)]  # V x (B*N, F)
        return torch.stack(per_view, dim=1).reshape(b, n, v * self.features_per_view)


class FrozenEncoder:
    """A trained :class:`ViewEncoder` as a function of one view's frames: ``(K, C, H, W)`` uint8 -> ``(K, F)``.

    Args:
        encoder: The trained encoder; put in eval mode (BatchNorm uses its running statistics), no gradients.
        views: The views the encoder was trained on, in order; with one backbone per view, a view's place
            here picks its backbone.
        identity: The encoder's identity (see :func:`dlfd_lightning.io.checkpoints.encoder_hash`).
        batch_size: Frames per forward pass.
        device: Where it runs while encoding; None takes CUDA when available, else the CPU. Between calls
            the encoder waits on the CPU, so a process that only reads features never holds GPU memory.
        source: Where the encoder came from, for messages.
    """

    def __init__(
        self,
        encoder: ViewEncoder,
        views: Sequence[str],
        identity: str,
        batch_size: int = 256,
        device: str | None = None,
        source: str = "the encoder",
    ) -> None:
        if batch_size < 1:
            raise ValueError(f"FrozenEncoder batch_size must be >= 1, got {batch_size}")
        self.encoder = encoder.eval().requires_grad_(False)
        self.views = list(views)
        self.identity = identity
        self.batch_size = batch_size
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.source = source

    @property
    def feature_dim(self) -> int:
        """Features F per frame."""
        return self.encoder.features_per_view

    def backbone_index(self, view: str) -> int:
        """The backbone that encodes ``view``: 0 when shared, else the view's place in training.

        Raises:
            CheckpointError: If the encoder has one backbone per view and none was trained for ``view``.
        """
        if len(self.encoder.backbones) == 1:
            return 0
        if view not in self.views:
            raise CheckpointError(
                f"{self.source} has one backbone per view, trained for {self.views}; view {view!r} has none "
                "(use those views, or an encoder trained with shared_encoder=true)"
            )
        return self.views.index(view)

    def __call__(self, frames: np.ndarray, view: str) -> np.ndarray:
        """(K, C, H, W) uint8 frames of ``view`` -> (K, F) float32 features."""
        backbone = self.encoder.backbones[self.backbone_index(view)]
        out = np.empty((len(frames), self.feature_dim), dtype=np.float32)  # (K, F)
        # the encoder waits on the CPU; moving it there and back walks every submodule (about 1 ms for the
        # F-CNN), which a streaming policy calling this once per frame cannot afford, so only move for a GPU
        moves = self.device.type != "cpu"
        if moves:
            backbone.to(self.device)
        try:
            with torch.inference_mode():
                for start in range(0, len(frames), self.batch_size):
                    chunk = torch.from_numpy(np.array(frames[start : start + self.batch_size]))  # (b, C, H, W)
                    x = pixels_to_input(chunk.to(self.device))  # the scaling ViewEncoder.forward applies
                    out[start : start + len(chunk)] = backbone(x).float().cpu().numpy()  # (b, F)
        finally:
            if moves:
                backbone.cpu()
        return out

    def encode_views(self, frames: np.ndarray, views: Sequence[str]) -> np.ndarray:
        """(V, C, H, W) uint8: one frame of each of ``views`` -> (V, F) float32 features.

        Views that share a backbone are encoded in one forward pass (a streaming policy's one frame per view).
        """
        out = np.empty((len(views), self.feature_dim), dtype=np.float32)  # (V, F)
        by_backbone: dict[int, list[int]] = {}
        for i, view in enumerate(views):
            by_backbone.setdefault(self.backbone_index(view), []).append(i)
        for places in by_backbone.values():
            out[places] = self(frames[places], views[places[0]])
        return out
