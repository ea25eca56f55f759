"""Feed-forward CNN models (the F-CNN family of the paper's Table 1), trained with Adam."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from lightning.pytorch.cli import OptimizerCallable
from torch import Tensor, nn
from torch.nn import functional as F

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import SpecLike
from dlfd_lightning.models.heads import DenseHead
from dlfd_lightning.tasks.base import PoseTask, adam


class CNNRegressionTask(PoseTask):
    """Per-frame CNN encoder, AUG fusion with the robot state (and calibration), dense head.

    Args:
        backbone: encoder name (``fcnn``, ``lenet``, ``alexnet``, ``vgg19``, ``resnet18``, ``googlenet``
            or any timm model name); built without downloaded weights.
        backbone_kwargs: constructor arguments of the backbone (e.g. F-CNN ``widths``).
        backbone_weights: optional local weights file for the backbone.
        shared_encoder: one encoder for all views (default) or one per view.
        image_features: width of the projected image features per step.
        state_features: width of the robot-state branch.
        calibration_features: width of the calibration branch (0 drops it).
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
        augment_shift: training-time random shift of the frames, up to this many pixels (0: none).
        augment_jitter: training-time brightness and contrast jitter, factors in ``[1 - j, 1 + j]`` (0: none).
        augment_command_offset: training-time std (mm) of one random position offset added to every command
            of a window and to its labels, a steady servo error (0: none; see
            :class:`~dlfd_lightning.tasks.augmentation.CommandOffset`).
        loss: ``mse`` (the default) or ``l1``: the mean absolute error, robust to the sudden changes of motion
            that dominate a squared loss, and the paper's AE and the position error in mm are means of
            absolute errors.

    Raises:
        ValueError: If the spec serves cached features (this task reads frames) or ``cross_weight`` < 0.
    """

    def __init__(
        self,
        backbone: str = "fcnn",
        backbone_kwargs: Mapping[str, Any] | None = None,
        backbone_weights: str | None = None,
        shared_encoder: bool = True,
        image_features: int = 30,
        state_features: int = 25,
        calibration_features: int = 25,
        head_hidden: Sequence[int] = (20,),
        l1_penalty: float = 0.0,
        cross_weight: float = 0.0,
        optimizer: OptimizerCallable = adam,
        spec: SpecLike | None = None,
        residual_to: str = "last_command",
        init_from: str | None = None,
        augment_shift: int = 0,
        augment_jitter: float = 0.0,
        augment_command_offset: float = 0.0,
        loss: str = "mse",
    ) -> None:
        super().__init__(spec, residual_to, init_from)
        if self.spec.serves_features:
            raise ValueError(
                "CNNRegressionTask learns from frames, but the data serves cached features (data.encoder_ckpt is "
                "set); drop data.encoder_ckpt, or train a RecurrentTask on the features"
            )
        if cross_weight < 0:
            raise ValueError(f"cross_weight must be >= 0, got {cross_weight}")
        self.use_loss(loss)
        self.use_command_offset_augment(augment_command_offset)
        self.save_hyperparameters(ignore=["optimizer"])
        self.optimizer = optimizer
        self.l1_penalty = l1_penalty
        self.cross_weight = cross_weight
        self.encoder = self.make_encoder(backbone, backbone_kwargs, backbone_weights, shared_encoder)
        self.augment = self.make_augment(augment_shift, augment_jitter)
        self.fusion = self.make_fusion(
            self.encoder.features_per_view, image_features, state_features, calibration_features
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
