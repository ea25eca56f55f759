"""The parts a task builds from its data spec: encoder, fusion, frame augmentation, the zeroed output layer.

:class:`ModelParts` is mixed into :class:`~dlfd_lightning.tasks.base.PoseTask`, so a task's ``__init__`` reads
``self.encoder = self.make_encoder("fcnn")``: every size comes from ``self.spec``, never from a config.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import Tensor, nn

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.io.weights import load_backbone_weights
from dlfd_lightning.models.augment import FrameAugment
from dlfd_lightning.models.encoder import ViewEncoder
from dlfd_lightning.models.fusion import Fusion
from dlfd_lightning.models.heads import zero_output_layer
from dlfd_lightning.models.normalizer import Normalizer
from dlfd_lightning.tasks.augmentation import frame_augment


class ModelParts:
    """Builders of a task's modules, sized from ``self.spec``; the host is a LightningModule with a normaliser."""

    spec: DataSpec
    normalizer: Normalizer
    fusion: Fusion
    """The AUG fusion of a task (set by the subclass, usually with :meth:`make_fusion`)."""

    @property
    def num_outputs(self) -> int:
        """Outputs of the model: H steps of 7 pose elements."""
        return self.spec.horizon * K.POSE_DIM

    def make_encoder(
        self,
        backbone: str,
        backbone_kwargs: Mapping[str, Any] | None = None,
        backbone_weights: str | None = None,
        shared: bool = True,
    ) -> ViewEncoder:
        """A per-view CNN encoder for the spec's views and channels, optionally from a local weights file."""
        encoder = ViewEncoder(self.spec.num_views, self.spec.in_chans, backbone, backbone_kwargs, shared=shared)
        if backbone_weights is not None:
            for module in encoder.backbones:
                load_backbone_weights(module, backbone_weights)
        return encoder

    def make_fusion(
        self, features_per_view: int, image_features: int, state_features: int, calibration_features: int
    ) -> Fusion:
        """The AUG fusion of V views' features, the robot state and the calibration, sized from the spec."""
        spec = self.spec
        views = spec.num_views
        return Fusion(
            views * features_per_view,
            spec.state_dim,
            views * spec.calibration_dim,
            image_features,
            state_features,
            calibration_features,
        )

    def fuse(self, features: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """(B, N, V*F) image features and the batch's state and calibration -> (B, N, L) fused, standardised."""
        return self.fusion(
            features,
            self.normalizer.state(batch[K.STATE]),  # (B, N, D)
            self.normalizer.calibration(batch[K.CALIBRATION]),  # (B, V, C)
        )

    @staticmethod
    def encode_frames(encoder: ViewEncoder, batch: dict[str, Tensor]) -> Tensor:
        """(B, N, V*F) the encoder's features of the batch's frames, or its ``frame_features`` when given.

        The streaming policy encodes each frame once, when it arrives, and hands the window's features in.
        """
        return batch[K.FRAME_FEATURES] if K.FRAME_FEATURES in batch else encoder(batch[K.IMAGES])

    def make_augment(self, shift: int, jitter: float) -> FrameAugment:
        """Frame augmentation of training batches: shifts up to ``shift`` px, brightness and contrast ``jitter``."""
        return frame_augment(self.spec, shift, jitter)

    def start_at_reference(self, head: nn.Module) -> None:
        """Zero the last linear layer of ``head``: the untrained model then predicts the reference exactly."""
        zero_output_layer(head)

    def as_steps(self, flat: Tensor) -> Tensor:
        """(B, H * 7) head output -> (B, H, 7)."""
        return flat.unflatten(-1, (self.spec.horizon, K.POSE_DIM))
