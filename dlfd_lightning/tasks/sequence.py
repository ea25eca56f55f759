"""Recurrent heads over windows of per-frame features: the second stage of the paper's two-stage training."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

from lightning.pytorch.cli import OptimizerCallable
from torch import Tensor, nn

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import SpecLike
from dlfd_lightning.models.encoder import ViewEncoder
from dlfd_lightning.models.heads import RNN_TYPES, DenseHead, RecurrentHead
from dlfd_lightning.tasks.base import PoseTask, adam
from dlfd_lightning.tasks.settings import AugmentSettings, EncoderSettings, FusionSettings, coerce

HEADS = (*RNN_TYPES, "dense")


class RecurrentTask(PoseTask):
    """AUG fusion of V per-view feature vectors, robot state and calibration per step, then an RNN head.

    Without a backbone (the default) the inputs are windows of cached features ``(B, N, V, F)`` of a frozen
    encoder, served by ``DLfDDataModule(encoder_ckpt=...)``; the data's spec holds their ``feature_dim`` and
    ``encoder_hash``, so the checkpoint records whose features the head learnt on and refuses others.
    With a ``backbone`` the task owns a :class:`ViewEncoder` and trains CNN and head end-to-end on frames.

    Args:
        head: ``lstm``, ``gru``, ``rnn`` (a :class:`RecurrentHead`) or ``dense`` (a :class:`DenseHead` over
            the flattened window).
        hidden: units of each recurrent layer (unused by ``dense``).
        dense: hidden widths of the dense layers after the last recurrent step, or of the dense head.
        encoder: the per-frame image encoder (:class:`~dlfd_lightning.tasks.settings.EncoderSettings`, or its
            dict); its default names no backbone: the task reads cached features. With a backbone it learns
            from frames end-to-end.
        fusion: the widths of the AUG fusion (:class:`~dlfd_lightning.tasks.settings.FusionSettings`).
        augment: training-time augmentation (:class:`~dlfd_lightning.tasks.settings.AugmentSettings`); frames
            are augmented only with a backbone.
        optimizer: optimiser factory (default Adam, lr 1e-3).
        spec: the data the model is built for (see :class:`PoseTask`; linked from the data).
        residual_to: the baseline the model corrects (see :class:`PoseTask`).
        init_from: where ``fit`` starts: ``zoo:NAME`` or a checkpoint of this task (see :class:`PoseTask`).
        loss: the pose loss (see :meth:`PoseTask.use_loss`): ``mse`` (the default) or ``l1``.

    Raises:
        ValueError: For an unknown head, unless exactly one of ``backbone`` and the spec's features is given, or
            for augmentation without a backbone (cached features cannot be augmented).
    """

    SETTINGS: ClassVar[Mapping[str, type[Any]]] = {
        "encoder": EncoderSettings,
        "fusion": FusionSettings,
        "augment": AugmentSettings,
    }

    def __init__(
        self,
        head: str = "gru",
        hidden: Sequence[int] = (150, 100),
        dense: Sequence[int] = (50, 40),
        encoder: EncoderSettings = EncoderSettings(backbone=None),
        fusion: FusionSettings = FusionSettings(),
        augment: AugmentSettings = AugmentSettings(),
        optimizer: OptimizerCallable = adam,
        spec: SpecLike | None = None,
        residual_to: str = "last_command",
        init_from: str | None = None,
        loss: str = "mse",
    ) -> None:
        super().__init__(spec, residual_to, init_from)
        encoder = coerce(encoder, EncoderSettings(backbone=None), "encoder")
        fusion = coerce(fusion, FusionSettings(), "fusion")
        augment = coerce(augment, AugmentSettings(), "augment")
        backbone = encoder.backbone
        feature_dim = self.spec.feature_dim
        if head not in HEADS:
            raise ValueError(f"RecurrentTask head must be one of {list(HEADS)}, got {head!r}")
        if backbone is None and feature_dim < 1:
            raise ValueError(
                "RecurrentTask has no inputs: give --data.frames.encoder_ckpt ENCODER.ckpt (a trained CNN, whose "
                "cached features it then reads), or a backbone to learn from frames end-to-end"
            )
        if backbone is not None and feature_dim > 0:
            raise ValueError(
                f"RecurrentTask got backbone={backbone!r} (learn from frames) but feature_dim={feature_dim} (the data "
                "serves cached features: data.encoder_ckpt is set); drop one of them"
            )
        if backbone is None and (augment.shift or augment.jitter):
            raise ValueError(
                f"RecurrentTask got augment.shift={augment.shift}, augment.jitter={augment.jitter} but reads cached "
                "features: augmentation needs frames (a backbone); drop the augmentation or give a backbone"
            )
        self.use_loss(loss)
        self.use_command_offset_augment(augment.command_offset)
        self.save_hyperparameters(ignore=["optimizer"])
        self.optimizer = optimizer
        self.encoder: ViewEncoder | None = None
        if backbone is not None:
            self.encoder = self.make_encoder(backbone, encoder.kwargs, encoder.weights, encoder.shared)
            self.augment = self.make_augment(augment.shift, augment.jitter)
            feature_dim = self.encoder.features_per_view
        self.fusion = self.make_fusion(
            feature_dim, fusion.image_features, fusion.state_features, fusion.calibration_features
        )
        self.head: nn.Module = (
            DenseHead(self.fusion.out_features, self.spec.window, dense, self.num_outputs)
            if head == "dense"
            else RecurrentHead(head, self.fusion.out_features, hidden, dense, self.num_outputs)
        )
        self.start_at_reference(self.head)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """(batch dict) -> (B, H, 7) standardised residual."""
        if self.encoder is None:
            features = batch[K.IMAGES].flatten(2).float()  # (B, N, V, F) cached features -> (B, N, V*F)
        else:
            features = self.encode_frames(self.encoder, batch)  # (B, N, V, C, H, W) frames -> (B, N, V*F)
        return self.as_steps(self.head(self.fuse(features, batch), batch[K.PAD_MASK]))  # (B, H, 7)
