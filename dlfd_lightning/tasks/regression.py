"""Feed-forward CNN models (the F-CNN family of the paper's Table 1), trained with Adam."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

from lightning.pytorch.cli import OptimizerCallable
from torch import Tensor, nn
from torch.nn import functional as F

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import SpecLike
from dlfd_lightning.models.heads import DenseHead
from dlfd_lightning.tasks.base import PoseTask, adam
from dlfd_lightning.tasks.settings import AugmentSettings, EncoderSettings, FusionSettings, coerce


class CNNRegressionTask(PoseTask):
    """Per-frame CNN encoder, AUG fusion with the robot state (and calibration), dense head.

    Args:
        encoder: the per-frame image encoder (:class:`~dlfd_lightning.tasks.settings.EncoderSettings`, or its
            dict); it must name a backbone.
        fusion: the widths of the AUG fusion (:class:`~dlfd_lightning.tasks.settings.FusionSettings`).
        augment: training-time augmentation (:class:`~dlfd_lightning.tasks.settings.AugmentSettings`).
        head_hidden: hidden widths of the dense head.
        l1_penalty: weight of an L1 (Lasso) penalty on the weights, added to the loss.
        cross_weight: weight of an auxiliary loss (0: none) that asks a linear map of each view's image
            features of step t to give the red cross's position in that view (x, y in [-1, 1], from the
            recorded track g). The pose target says only indirectly where the cross is; this says it
            directly, so the encoder learns to find the cross instead of recognising the training trials
            (the pose-regression pretraining of deep visuomotor policies). g is needed for training only.
        optimizer: optimiser factory (default Adam, lr 1e-3).
        spec: the data the model is built for (see :class:`PoseTask`; linked from the data).
        residual_to: the baseline the model corrects (see :class:`PoseTask`).
        init_from: where ``fit`` starts: ``zoo:NAME`` or a checkpoint of this task (see :class:`PoseTask`).
        loss: the pose loss (see :meth:`PoseTask.use_loss`): ``mse`` (the default) or ``l1``.

    Raises:
        ValueError: If the spec serves cached features (this task reads frames), the encoder names no
            backbone, or ``cross_weight`` < 0.
    """

    SETTINGS: ClassVar[Mapping[str, type[Any]]] = {
        "encoder": EncoderSettings,
        "fusion": FusionSettings,
        "augment": AugmentSettings,
    }

    def __init__(
        self,
        encoder: EncoderSettings = EncoderSettings(),
        fusion: FusionSettings = FusionSettings(),
        augment: AugmentSettings = AugmentSettings(),
        head_hidden: Sequence[int] = (20,),
        l1_penalty: float = 0.0,
        cross_weight: float = 0.0,
        optimizer: OptimizerCallable = adam,
        spec: SpecLike | None = None,
        residual_to: str = "last_command",
        init_from: str | None = None,
        loss: str = "mse",
    ) -> None:
        super().__init__(spec, residual_to, init_from)
        encoder = coerce(encoder, EncoderSettings(), "encoder")
        fusion = coerce(fusion, FusionSettings(), "fusion")
        augment = coerce(augment, AugmentSettings(), "augment")
        if self.spec.serves_features:
            raise ValueError(
                "CNNRegressionTask learns from frames, but the data serves cached features (data.encoder_ckpt is "
                "set); drop data.encoder_ckpt, or train a RecurrentTask on the features"
            )
        if encoder.backbone is None:
            raise ValueError("CNNRegressionTask learns from frames: its encoder must name a backbone")
        if cross_weight < 0:
            raise ValueError(f"cross_weight must be >= 0, got {cross_weight}")
        self.use_loss(loss)
        self.use_command_offset_augment(augment.command_offset)
        self.save_hyperparameters(ignore=["optimizer"])
        self.optimizer = optimizer
        self.l1_penalty = l1_penalty
        self.cross_weight = cross_weight
        self.encoder = self.make_encoder(encoder.backbone, encoder.kwargs, encoder.weights, encoder.shared)
        self.augment = self.make_augment(augment.shift, augment.jitter)
        self.fusion = self.make_fusion(
            self.encoder.features_per_view, fusion.image_features, fusion.state_features, fusion.calibration_features
        )
        self.head = DenseHead(self.fusion.out_features, self.spec.window, head_hidden, self.num_outputs)
        self.start_at_reference(self.head)
        # built only when used, so checkpoints without the auxiliary target keep their exact keys
        self.cross_head = nn.Linear(self.encoder.features_per_view, 2) if cross_weight > 0 else None

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """(batch dict) -> (B, H, 7) standardised residual."""
        return self._encode(batch)[0]

    def output_and_auxiliary_losses(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """The (B, H, 7) standardised residual and, with ``cross_weight``, the weighted cross loss."""
        output, features = self._encode(batch)
        if self.cross_head is None:
            return output, {}
        if K.CROSS not in batch:
            raise KeyError(f"cross_weight is {self.cross_weight} but the batch has no {K.CROSS!r} (the cross track g)")
        last = features[:, -1].unflatten(-1, (self.encoder.num_views, -1))  # (B, V, F): the frames of step t
        cross = self.cross_head(last)  # (B, V, 2)
        return output, {"cross_loss": self.cross_weight * F.mse_loss(cross, batch[K.CROSS].to(cross.dtype))}

    def _encode(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(batch dict) -> the (B, H, 7) standardised residual and the (B, N, V*F) image features it came from."""
        features = self.encode_frames(self.encoder, batch)  # (B, N, V*F)
        fused = self.fuse(features, batch)  # (B, N, L)
        return self.as_steps(self.head(fused, batch[K.PAD_MASK])), features

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        """Loss plus the optional L1 weight penalty."""
        loss = self._shared_step(batch, "train")
        if self.l1_penalty > 0:
            penalty = sum(p.abs().sum() for name, p in self.named_parameters() if name.endswith("weight"))
            loss = loss + self.l1_penalty * penalty
        return loss
