"""The end-to-end model: per-view CNN encoder -> AUG fusion -> head -> 7-D pose delta."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from dlfd_lightning.models.backbones import build_backbone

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
        weights: optional local weights file for the backbone(s).
        shared: one backbone for all views (default) or one per view.
    """

    def __init__(
        self,
        num_views: int,
        in_chans: int,
        backbone: str,
        backbone_kwargs: Mapping[str, Any] | None = None,
        weights: str | None = None,
        shared: bool = True,
    ) -> None:
        super().__init__()
        kwargs = dict(backbone_kwargs or {})
        count = 1 if shared else num_views
        self.backbones = nn.ModuleList(
            build_backbone(backbone, in_chans=in_chans, weights=weights, **kwargs) for _ in range(count)
        )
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
