"""The LightningModule base every task shares: data contract, normalisation, loss, metrics, baselines, predict.

A concrete task builds its model from :attr:`PoseTask.spec` (helpers: :meth:`PoseTask.make_encoder`,
:meth:`PoseTask.make_fusion`, :meth:`PoseTask.fuse`, :meth:`PoseTask.start_at_reference`) and implements
:meth:`PoseTask.forward` (a batch dict -> (B, H, 7) standardised residual to the reference baseline);
everything that decides how a result is measured lives here, once.
"""

from __future__ import annotations

import inspect
import json
import logging
from collections.abc import Mapping, MutableMapping, Sequence
from pathlib import Path
from types import FrameType
from typing import Any, cast

import lightning.pytorch as pl
import torch
from lightning.pytorch.cli import OptimizerCallable
from lightning.pytorch.trainer.states import TrainerFn
from lightning.pytorch.utilities import rank_zero_info
from torch import Tensor, nn

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.distributed import report_folder
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.spec import DataSpec, SpecLike
from dlfd_lightning.data.sampling import seed_batch
from dlfd_lightning.evaluation.bands import Bands
from dlfd_lightning.evaluation.baselines import BASELINES
from dlfd_lightning.evaluation.metrics import (
    METRIC_NAMES,
    PoseErrors,
    TrialErrors,
    position_error_mm,
    reported_steps,
    split_step_key,
    step_key,
)
from dlfd_lightning.evaluation.plots import plot_error_by_horizon, plot_error_by_trial
from dlfd_lightning.io.checkpoints import read_checkpoint
from dlfd_lightning.io.format import (
    CHECKPOINT_FORMAT,
    FORMAT_KEY,
    TASK_CLASS_KEY,
    check_format,
    checkpoint_spec,
    class_path_of,
)
from dlfd_lightning.io.weights import load_backbone_weights
from dlfd_lightning.models.augment import FrameAugment
from dlfd_lightning.models.encoder import ViewEncoder
from dlfd_lightning.models.fusion import Fusion
from dlfd_lightning.models.heads import zero_output_layer
from dlfd_lightning.models.normalizer import Normalizer

log = logging.getLogger(__name__)

PREDICTORS = ("model", *BASELINES)
LOSSES = ("mse", "l1")
"""The pose losses of the gradient-trained tasks: mean squared or mean absolute error of the standardised residual."""
# Title of the printed table of each stage.
STAGE_TITLES = {"val": "validation", "test": "test"}


def adam(params: Any) -> torch.optim.Optimizer:
    """The default optimiser of the gradient-trained tasks: Adam with the paper's learning rate."""
    return torch.optim.Adam(params, lr=1e-3)


class PoseTask(pl.LightningModule):
    """Predict the next H commanded poses of Arm 2 from a window of views and robot state.

    The model's output is its correction to a baseline (``residual_to``), divided by the correction's spread
    on the training trials; its last layer starts at zero (:meth:`start_at_reference`), so the untrained
    model is that baseline exactly and training can only start from the bar it has to clear.

    Args:
        spec: The data the model is built for (views, window, image size, state fields, feature size and
            encoder, horizon, ...): a :class:`~dlfd_lightning.core.spec.DataSpec` or its dict; None takes the
            default spec. The CLI links it from the DataModule; it is saved in every checkpoint as plain data,
            so a mismatch is refused when the model meets other data.
        residual_to: The baseline the model corrects, a name of :data:`~dlfd_lightning.evaluation.baselines.BASELINES`:
            ``last_command`` (the default and the strongest: the command sent at t-1 plus the last measured
            step), ``constant_velocity`` or ``persistence``.
        init_from: Where ``fit`` starts: a zoo entry (``zoo:NAME``) or a task checkpoint of this class, built
            for the same data spec; its weights and normalisation statistics are loaded at the fit's setup (a
            resumed ``--ckpt_path`` then replaces them). None: the task's own initialisation.

    Raises:
        ValueError: For an unknown ``residual_to``.
    """

    fusion: Fusion
    """The AUG fusion of a task (set by the subclass, usually with :meth:`make_fusion`)."""
    optimizer: OptimizerCallable | None = None
    """The optimiser factory of a gradient-trained task (see :meth:`configure_optimizers`)."""
    loss_kind: str = "mse"
    """One of :data:`LOSSES`: the pose loss of a gradient-trained task (see :meth:`use_loss`, :meth:`pose_loss`)."""
    gives_band: bool = False
    """Whether the task gives a predictive spread (:meth:`output_and_std`): then it scores and calibrates a band."""

    def __init__(
        self, spec: SpecLike | None = None, residual_to: str = "last_command", init_from: str | None = None
    ) -> None:
        super().__init__()
        if residual_to not in BASELINES:
            raise ValueError(f"residual_to must be one of {list(BASELINES)}, got {residual_to!r}")
        self.spec = DataSpec.coerce(spec)
        self.residual_to = residual_to
        # where fit starts from (see load_initial_weights); loaded at setup, so a resumed checkpoint wins
        self.init_from = init_from
        self._initialised = False
        # training-time frame augmentation of a task that reads frames (see make_augment); an instance
        # attribute, not a class one: a class default would shadow the submodule a task registers here
        self.augment: FrameAugment | None = None
        # std (mm) of the training-time command offset and the state columns it shifts (see
        # use_command_offset_augment); 0: none
        self.command_offset_std = 0.0
        self._command_columns: list[int] = []
        horizon = self.spec.horizon
        self.normalizer = Normalizer(self.spec.state_dim, self.spec.calibration_dim, horizon)
        self.metrics = nn.ModuleDict(
            {stage: nn.ModuleDict({p: PoseErrors(horizon) for p in PREDICTORS}) for stage in ("val", "test")}
        )
        # every window's position errors with its trial: the report of each held-out trial
        self.trial_errors = nn.ModuleDict({stage: TrialErrors(PREDICTORS, horizon) for stage in ("val", "test")})
        # the per-step curves and per-trial errors of the last epoch of each stage, for the reports and plots
        self._curves: dict[str, dict[str, dict[str, list[float]]]] = {}
        self._by_trial: dict[str, dict[int, dict[str, list[float]]]] = {}
        # a task with a spread: its band's calibration (saved in the checkpoint) and band metrics
        self.bands: Bands | None = Bands(horizon) if self.gives_band else None

    def prediction_optimizer_state(self) -> dict[str, Any] | None:
        """The optimizer state this model's predictions need, which a zoo entry stores beside its weights.

        None for a gradient-trained task (its optimizer only trains); KF-RMLP's band comes from its filter's
        covariance ``P``, which lives in the filter's state.
        """
        return None

    @property
    def num_outputs(self) -> int:
        """Outputs of the model: H steps of 7 pose elements."""
        return self.spec.horizon * K.POSE_DIM

    def save_hyperparameters(
        self,
        *args: Any,
        ignore: Sequence[str] | str | None = None,
        frame: FrameType | None = None,
        logger: bool = True,
    ) -> None:
        """Lightning's ``save_hyperparameters``, with the spec stored as the plain dict of :attr:`spec`.

        Plain data, so ``torch.load(checkpoint, weights_only=True)`` needs no class of this package.
        """
        current = inspect.currentframe()
        super().save_hyperparameters(
            *args, ignore=ignore, frame=frame or (current.f_back if current else None), logger=logger
        )
        stores = (self._hparams, self._hparams_initial)
        for hparams in cast(tuple[MutableMapping[str, Any], ...], stores):
            if "spec" in hparams:
                hparams["spec"] = self.spec.to_dict()

    @classmethod
    def load_from_checkpoint(cls, checkpoint_path: Any, *args: Any, **kwargs: Any) -> Any:
        """Lightning's ``load_from_checkpoint``, once :func:`~dlfd_lightning.io.checkpoints.read_checkpoint` passed it.

        Raises:
            CheckpointError: For a missing, damaged or old checkpoint, before Lightning reads it.
        """
        if isinstance(checkpoint_path, (str, Path)):
            read_checkpoint(checkpoint_path)
        return super().load_from_checkpoint(checkpoint_path, *args, **kwargs)

    # Parts a task builds from its spec -----------------------------------------------------------------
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
        return Fusion(
            spec.num_views * features_per_view,
            spec.state_dim,
            spec.num_views * spec.calibration_dim,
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
        """(B, N, V*F) the task's encoder's features of the batch's frames: ``frame_features`` when given.

        The streaming policy encodes each frame once, when it arrives, and hands the window's features in.
        """
        return batch[K.FRAME_FEATURES] if K.FRAME_FEATURES in batch else encoder(batch[K.IMAGES])

    def make_augment(self, shift: int, jitter: float) -> FrameAugment:
        """Frame augmentation for training batches, applied on the batch's device (see :meth:`augmented`).

        Random shifts of up to ``shift`` px, brightness and contrast jitter of up to ``jitter``; validation,
        test and predict batches are never augmented.
        """
        size = self.spec.image_size
        return FrameAugment((size[0], size[1]), shift, jitter)

    def use_command_offset_augment(self, std: float) -> None:
        """Shift every command of a training window by one random position offset of ``std`` mm (0: none).

        On the real data the commands lead the measured pose by a servo lag, so in the training trials the lead
        grows with the speed, and a model learns "a large lead: fast motion ahead". A trial whose commands sit
        at a steady offset from a nearly still arm (validation trial 42) then gets motion it never makes. The
        shift is what a steady-state servo error does: every command the window holds (its last command, the
        command offsets in its state) and every label move together, so the correction to the
        command-based baselines is the same, and the model learns that a constant lead alone tells no motion.

        Raises:
            ValueError: For a negative ``std``, or a ``std`` > 0 with no command offsets in the spec's state.
        """
        if std < 0:
            raise ValueError(f"augment_command_offset must be >= 0 mm, got {std}")
        if std > 0 and K.COMMAND_OFFSETS_FIELD not in dict(self.spec.state_fields):
            raise ValueError(
                f"augment_command_offset={std} shifts the commands in the state, but the state has none "
                f"({[name for name, _ in self.spec.state_fields]}): set data.command_history >= 1"
            )
        self.command_offset_std = float(std)
        position = range(K.POS_SLICE.start, K.POS_SLICE.stop)
        start, self._command_columns = 0, []  # the position columns of every command offset in the state
        for name, size in self.spec.state_fields:
            if name == K.COMMAND_OFFSETS_FIELD:
                self._command_columns += [
                    start + k * K.POSE_DIM + i for k in range(size // K.POSE_DIM) for i in position
                ]
            start += size

    def augmented(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The batch with its frames and commands augmented (a new dict; the loader's stays), or the batch itself.

        The training step calls this on the batch already on its device; validation, test and predict never do.
        """
        out = batch
        if self.augment is not None and self.augment.active and batch[K.IMAGES].dtype == torch.uint8:
            out = {**out, K.IMAGES: self.augment(batch[K.IMAGES])}
        if self.command_offset_std > 0:
            out = self._shift_commands(out)
        return out

    def _shift_commands(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The batch with one random (B, 3) position offset added to every command it holds."""
        last = batch[K.LAST_COMMAND]  # (B, 7)
        offset = torch.randn(last.shape[0], 3, device=last.device, dtype=torch.float64) * self.command_offset_std
        columns = self._command_columns
        state = batch[K.STATE].clone()  # (B, N, D)
        shift = offset.repeat(1, len(columns) // 3)[:, None].to(state.dtype)  # (B, 1, 3K): each command, each step
        state[..., columns] += shift
        last, label = last.clone(), batch[K.NEXT_POSE].clone()  # (B, 7), (B, H, 7)
        last[:, K.POS_SLICE] += offset.to(last.dtype)
        label[..., K.POS_SLICE] += offset[:, None].to(label.dtype)
        return {**batch, K.STATE: state, K.LAST_COMMAND: last, K.NEXT_POSE: label}

    def use_loss(self, loss: str) -> None:
        """Train with the pose loss ``loss``: ``mse`` or ``l1`` (see :meth:`pose_loss`).

        Raises:
            ValueError: For another name.
        """
        if loss not in LOSSES:
            raise ValueError(f"loss must be one of {list(LOSSES)}, got {loss!r}")
        self.loss_kind = loss

    def start_at_reference(self, head: nn.Module) -> None:
        """Zero the last linear layer of ``head``: the untrained model then predicts the reference exactly.

        Every task calls this on the module that produces its outputs, once built.
        """
        zero_output_layer(head)

    def as_steps(self, flat: Tensor) -> Tensor:
        """(B, H * 7) head output -> (B, H, 7)."""
        return flat.unflatten(-1, (self.spec.horizon, K.POSE_DIM))

    def configure_optimizers(self) -> torch.optim.Optimizer:
        """The injected optimiser factory over all parameters."""
        if self.optimizer is None:
            raise NotImplementedError(
                f"{type(self).__name__} sets no optimizer and does not override configure_optimizers"
            )
        return self.optimizer(self.parameters())

    # What a concrete task provides ---------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """(batch dict) -> (B, H, 7) predicted residual to the reference, standardised."""
        raise NotImplementedError

    def output_and_std(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """A task with :attr:`gives_band`: the (B, H, 7) standardised output and its raw predictive std.

        The std is in pose units (mm for the position) and before calibration; the band is
        ``pose +- Z95 * scale * std`` (see :mod:`~dlfd_lightning.evaluation.bands`).
        """
        raise NotImplementedError(f"{type(self).__name__} gives no predictive spread")

    def extra_metrics(self, stage: str) -> dict[str, float]:
        """Hook: further metrics of the model for the end of a ``val`` or ``test`` epoch; none by default.

        For what only some models can measure (e.g. how often a confidence band holds the label). The task
        accumulates them itself and resets them here; each value is logged as ``{stage}/model/{name}`` and
        joins the model's row of the printed table and of ``test_metrics.json`` (baselines show ``-``).

        Args:
            stage: ``val`` or ``test``.

        Returns:
            ``{name: value}`` for the epoch just ended.
        """
        return {}

    # Shared machinery ----------------------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        """Start from ``init_from`` (fit only), then take normalisation statistics from the DataModule.

        The DataModule's statistics apply unless the initial weights or a checkpoint brought their own.
        """
        if stage == "fit" and self.init_from is not None and not self._initialised:
            self.load_initial_weights(self.init_from)
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if datamodule is None:
            return
        self.check_data_compatible(datamodule)
        statistics = getattr(datamodule, "statistics", None)
        if not bool(self.normalizer.fitted) and callable(statistics):
            self.normalizer.load_stats(statistics(self.residual_to))

    def load_initial_weights(self, source: str) -> None:
        """Take every weight and the normalisation statistics of a zoo entry (``zoo:NAME``) or a task checkpoint.

        Fine-tuning starts there: the entry must be a model of this task class, built for the same data spec
        (views in the same order, window, image size, state fields, horizon).

        Raises:
            CheckpointError: For an unknown, missing or altered source, another task class, another spec, or
                weights of other shapes.
        """
        checkpoint = read_checkpoint(source, "init_from")  # a zoo entry too
        state, task_class = checkpoint["state_dict"], checkpoint.get(TASK_CLASS_KEY)
        theirs = checkpoint_spec(checkpoint, f"init_from {source}")
        mine = class_path_of(self)
        if task_class is not None and task_class != mine:
            raise CheckpointError(f"init_from {source} is a {task_class}; this model is a {mine}")
        self._refuse_mismatch(self.spec, theirs, f"init_from {source}")
        try:
            self.load_state_dict(state, strict=True)
        except RuntimeError as err:
            raise CheckpointError(f"init_from {source}: its weights do not fit this model ({err})") from err
        self._initialised = True
        rank_zero_info(f"initial weights and normalisation statistics from {source}")

    def check_data_compatible(self, datamodule: Any) -> None:
        """Refuse a DataModule whose spec differs from the one the model was built for.

        Raises:
            CheckpointError: Naming every field that differs.
        """
        spec = getattr(datamodule, "spec", None)
        if isinstance(spec, DataSpec):
            self._refuse_mismatch(self.spec, spec, "data")

    @staticmethod
    def _refuse_mismatch(model: DataSpec, data: DataSpec, what: str) -> None:
        """Raise naming each field in which ``data`` (of ``what``) differs from the ``model``'s spec."""
        diff = model.differences(data)
        if not diff:
            return
        fields = [name for name, _, _ in diff]
        hint = (
            "serve what the model was trained on: frames (no data.encoder_ckpt) for feature_dim 0, else the "
            "features of its encoder (data.encoder_ckpt = that encoder's checkpoint)"
            if {"encoder_hash", "feature_dim"} & set(fields)
            else "configure the data as the model was trained"
        )
        listed = "; ".join(f"{name}: model {mine}, {what} {theirs}" for name, mine, theirs in diff)
        raise CheckpointError(f"the model was built for other data ({listed}); {hint}")

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Stamp the checkpoint format (later versions refuse or convert old files) and the task's class."""
        checkpoint[FORMAT_KEY] = CHECKPOINT_FORMAT
        checkpoint[TASK_CLASS_KEY] = class_path_of(self)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse checkpoints of another format, or built for other data than this model's spec.

        A banded task's checkpoint written before bands were calibrated has no ``bands.*`` entries: it loads
        with the uncalibrated band.
        """
        check_format(checkpoint, "the checkpoint")
        # the model may have been built from the current data's spec: the checkpoint's own record decides
        self._refuse_mismatch(checkpoint_spec(checkpoint, "the checkpoint"), self.spec, "data")
        if self.bands is not None:
            state = checkpoint.setdefault("state_dict", {})
            for name, value in self.bands.state_dict(prefix="bands.").items():
                state.setdefault(name, value.clone())

    def reference(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, H, 7) the ``residual_to`` baseline's poses for the batch: what a zero output predicts."""
        return BASELINES[self.residual_to](
            batch[K.CURRENT_POSE], batch[K.PREVIOUS_POSE], batch[K.LAST_COMMAND], self.spec.horizon
        )

    def predict_pose(self, batch: dict[str, Tensor], output: Tensor) -> Tensor:
        """(B, H, 7) standardised output -> (B, H, 7) predicted poses (float64)."""
        return self.normalizer.pose_from_output(self.reference(batch), output)

    def target(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, H, 7) the standardised residual of the batch's labels to the reference: the regression target."""
        return self.normalizer.target(self.reference(batch), batch[K.NEXT_POSE])

    def pose_loss(self, output: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """Mean squared (``loss_kind`` ``l1``: absolute) error of the (B, H, 7) output, over what varies.

        Only the labels that exist count, and only the elements whose residual varies in training. With the
        squared error the reference baseline's loss on the training trials is 1 by construction (the target
        is divided by its root mean square there), so a loss below 1 is a model better than its baseline.

        Raises:
            ValueError: If the output is not (B, H, 7) (a (B, 7) output would broadcast against the target).
        """
        b = batch[K.TARGET_MASK].shape[0]
        if output.shape != (b, self.spec.horizon, K.POSE_DIM):
            raise ValueError(
                f"{type(self).__name__}.forward must return (B, H, 7) = ({b}, {self.spec.horizon}, 7), "
                f"got {tuple(output.shape)}; reshape the head's (B, H * 7) output with as_steps()"
            )
        weight = self.loss_mask(batch).to(output.dtype)  # (B, H, 7)
        error = output - self.target(batch)  # (B, H, 7)
        per_element = error.abs() if self.loss_kind == "l1" else error.square()
        return (per_element * weight).sum() / weight.sum().clamp(min=1)

    def loss_mask(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, H, 7) the elements the pose loss counts: labels that exist, in elements whose residual varies.

        A constant element (the orientation, which the command shares with the pose) has nothing to learn and
        would dilute the loss.
        """
        return batch[K.TARGET_MASK][..., None] & (self.normalizer.residual_scale() > 0)

    def output_and_auxiliary_losses(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """The (B, H, 7) standardised output and any weighted auxiliary losses by name (none here).

        A task with an auxiliary target overrides this to compute both from one pass of its encoder;
        the step adds the auxiliary losses to the pose loss it optimises and logs each of them.
        """
        return self(batch), {}

    def scores_band(self, stage: str) -> bool:
        """Whether this step of ``stage`` scores the band: a task with a spread, outside fit's own validation.

        The spread can cost a second pass (KF-RMLP's Jacobian); fit's epoch-end validation does not need it.
        """
        fitting = self._trainer is not None and self.trainer.state.fn == TrainerFn.FITTING
        return self.bands is not None and stage in ("val", "test") and not fitting

    def _shared_step(self, batch: dict[str, Tensor], stage: str) -> Tensor:
        if stage == "train":
            batch = self.augmented(batch)
        std: Tensor | None = None
        if self.scores_band(stage):
            output, std = self.output_and_std(batch)  # (B, H, 7), (B, H, 7) pose units
            auxiliary: dict[str, Tensor] = {}
        else:
            output, auxiliary = self.output_and_auxiliary_losses(batch)  # (B, H, 7), {name: ()}
        loss = self.pose_loss(output, batch)
        batch_size = output.shape[0]
        # {stage}/loss stays the pose loss alone, comparable across tasks with and without auxiliary targets.
        # Its epoch value is the mean over every counted element (each batch weighted by its count), and the
        # evaluation stages sum it over the processes: the same figure from one process or several, whatever
        # the batches.
        evaluating = stage != "train"
        counted = int(self.loss_mask(batch).sum())
        self.log(f"{stage}/loss", loss, batch_size=max(counted, 1), prog_bar=stage != "test", sync_dist=evaluating)
        for name, value in auxiliary.items():
            self.log(f"{stage}/{name}", value, batch_size=batch_size, sync_dist=evaluating)
            loss = loss + value
        if stage in self.metrics:
            pose = self.predict_pose(batch, output)  # (B, H, 7)
            self.update_metrics(stage, batch, pose)
            if std is not None and self.bands is not None:
                self.bands.update(stage, pose, std, batch[K.NEXT_POSE], batch[K.TARGET_MASK])
        return loss

    def update_metrics(self, stage: str, batch: dict[str, Tensor], pred_pose: Tensor) -> None:
        """Score the model's (B, H, 7) poses and every baseline's on the same batch and labels."""
        true = batch[K.NEXT_POSE]  # (B, H, 7)
        mask = batch[K.TARGET_MASK]  # (B, H)
        true_z = self.normalizer.pose_z(true)
        known = (batch[K.CURRENT_POSE], batch[K.PREVIOUS_POSE], batch[K.LAST_COMMAND])
        preds = {"model": pred_pose}
        preds.update({name: fn(*known, self.spec.horizon) for name, fn in BASELINES.items()})
        for name, pose in preds.items():
            self._metric(stage, name).update(self.normalizer.pose_z(pose), true_z, pose, true, mask)
        errors = torch.stack([position_error_mm(preds[p], true) for p in PREDICTORS], dim=1)  # (B, P, H) mm
        cast(TrialErrors, self.trial_errors[stage]).update(batch[K.TRIAL], errors, mask)

    def on_train_batch_start(self, batch: Any, batch_idx: int) -> None:
        """Reseed the random state for this batch: a resumed run draws the augmentations an unbroken one drew."""
        seed_batch(self.current_epoch, batch_idx, self.global_rank)

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        """One optimisation step's loss."""
        return self._shared_step(batch, "train")

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        """Loss and metrics on validation trials."""
        self._shared_step(batch, "val")

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        """Loss and metrics on test trials."""
        self._shared_step(batch, "test")

    def predict_step(self, batch: dict[str, Tensor], batch_idx: int) -> dict[str, Tensor]:
        """The predicted (B, H, 7) poses of every window, with its trial and sample index.

        A task with a spread adds each pose's std (pose units, calibrated once the band is): the band is
        ``pose +- Z95 * std``.
        """
        if self.bands is None:
            pose = self.predict_pose(batch, self(batch))
            return {K.TRIAL: batch[K.TRIAL], K.TIME: batch[K.TIME], K.PRED_POSE: pose}
        output, std = self.output_and_std(batch)  # (B, H, 7), (B, H, 7)
        pose = self.predict_pose(batch, output)
        return {K.TRIAL: batch[K.TRIAL], K.TIME: batch[K.TIME], K.PRED_POSE: pose, K.PRED_STD: self.bands.band_std(std)}

    def on_validation_epoch_end(self) -> None:
        """Log validation metrics of the model and the baselines; print them after ``validate``.

        Inside ``fit`` the table would repeat every epoch, so only the ``validate`` entry point prints it
        (and writes ``val_metrics.json``).
        """
        table = self._log_metrics("val")
        if self.bands is not None and self.bands.fit_on_validation:  # a calibration run: fit the band, no table
            scale = self.bands.finish_fit()
            if scale is not None:
                rank_zero_info(f"band calibrated on the validation trials; position factors by step: {_rounded(scale)}")
            return
        if self.trainer.state.fn == TrainerFn.VALIDATING:
            self._report(table, "val")

    def on_test_epoch_end(self) -> None:
        """Log test metrics and print them as a table, model beside the baselines."""
        self._report(self._log_metrics("test"), "test")

    def _report(self, table: dict[str, dict[str, float]], stage: str) -> None:
        """Print ``table`` and write it to ``<log_dir>/<stage>_metrics.json``.

        For H > 1 also every step's metrics (``<stage>_metrics_by_step.json``) and the error-by-horizon PNG;
        for every H each trial's position error, the model's beside the baselines'
        (``<stage>_metrics_by_trial.json``, a table, and ``<stage>_error_by_trial.png`` against ``residual_to``).
        """
        rank_zero_info(format_table(table, title=f"{STAGE_TITLES[stage]} trials"))
        by_trial, steps = self._by_trial.get(stage, {}), reported_steps(self.spec.horizon)
        if by_trial:
            rank_zero_info(format_trial_table(by_trial, steps, self.residual_to, f"{STAGE_TITLES[stage]} trials"))
        # beside the logs: a run without a logger has no log folder, and the table is not strewn in the cwd
        folder = report_folder(self.trainer)
        if folder is not None:
            (folder / f"{stage}_metrics.json").write_text(json.dumps(table, indent=2))
            if self.spec.horizon > 1:
                # every step of every metric, for `python -m dlfd_lightning plot` to draw beside other runs
                (folder / f"{stage}_metrics_by_step.json").write_text(json.dumps(self._curves[stage], indent=2))
                curves = {name: values["pos_mm"] for name, values in self._curves[stage].items()}
                plot_error_by_horizon(
                    curves, folder / f"{stage}_error_by_horizon.png", title=f"{STAGE_TITLES[stage]} trials"
                )
            if by_trial:
                (folder / f"{stage}_metrics_by_trial.json").write_text(json.dumps(by_trial, indent=2))
                title = f"{STAGE_TITLES[stage]} trials, one by one"
                plot_error_by_trial(by_trial, steps, self.residual_to, folder / f"{stage}_error_by_trial.png", title)

    def _metric(self, stage: str, predictor: str) -> PoseErrors:
        return cast(PoseErrors, self.metrics[stage][predictor])  # type: ignore[index]

    def _log_metrics(self, stage: str) -> dict[str, dict[str, float]]:
        """Compute, reset and log every predictor's metrics at the reported horizon steps; keep the curves."""
        table: dict[str, dict[str, float]] = {}
        steps = reported_steps(self.spec.horizon)
        self._curves[stage] = {}
        for name in PREDICTORS:
            metric = self._metric(stage, name)
            # torchmetrics squeezes a one-element result to a scalar: back to (H,)
            values = {k: v.reshape(-1) for k, v in metric.compute().items()}  # {metric: (H,)}
            metric.reset()
            self._curves[stage][name] = {k: v.tolist() for k, v in values.items()}
            table[name] = {step_key(k, s): float(v[s - 1]) for s in steps for k, v in values.items()}
            for key, value in table[name].items():
                # computed from states summed over the processes, so equal on every one (their mean is exact)
                self.log(f"{stage}/{name}/{key}", float(value), sync_dist=True)
        trial_errors = cast(TrialErrors, self.trial_errors[stage])
        self._by_trial[stage] = trial_errors.compute()
        trial_errors.reset()
        extras = self.extra_metrics(stage)
        if self.bands is not None and self.scores_band(stage):
            extras.update(self.bands.compute(stage, steps))
        for key, extra in extras.items():
            table["model"][key] = float(extra)
            self.log(f"{stage}/model/{key}", float(extra), sync_dist=True)
        return table


def _rounded(scale: Tensor) -> list[list[float]]:
    """(H, 7) calibration factors -> their position columns, rounded, for a log line."""
    return [[round(float(v), 3) for v in row] for row in scale[:, K.POS_SLICE]]


def format_trial_table(
    by_trial: dict[int, dict[str, list[float]]], steps: list[int], reference: str, title: str = ""
) -> str:
    """Render each trial's mean position error (mm): the model, ``reference`` and the change, at ``steps``."""
    header = f"{'trial':<8}" + "".join(f"{f'step {s}: model / {reference}':>34}" for s in steps)
    lines = [f"{title} one by one: mean position error (mm) of the model and {reference}, and the change", header]
    for trial in sorted(by_trial):
        cells = []
        for s in steps:
            model, base = by_trial[trial]["model"][s - 1], by_trial[trial][reference][s - 1]
            cells.append(f"{f'{model:.4g} / {base:.4g} ({100 * (model / base - 1):+.0f}%)':>34}")
        lines.append(f"{trial:<8}" + "".join(cells))
    return "\n".join(lines)


def format_table(table: dict[str, dict[str, float]], title: str = "") -> str:
    """Render {predictor: {metric: value}} as fixed-width text tables, one per horizon step.

    Keys are metric names at step 1 and ``name@h`` at step h (see :func:`~dlfd_lightning.evaluation.metrics.step_key`).
    The columns are :data:`METRIC_NAMES`, then any further metric a row has (see
    :meth:`PoseTask.extra_metrics`); a row without one shows ``-`` there.
    """
    keys = [split_step_key(k) for values in table.values() for k in values]  # (metric, step)
    steps = sorted({step for _, step in keys})
    blocks = []
    for step in steps:
        extra = list(dict.fromkeys(m for m, s in keys if s == step and m not in METRIC_NAMES))
        columns = {m: max(10, len(m) + 2) for m in [*METRIC_NAMES, *extra]}  # name -> width, in order
        header = f"{'predictor':<18}" + "".join(f"{m:>{w}}" for m, w in columns.items())
        ahead = "" if len(steps) == 1 else f", horizon step {step}"
        lines = [f"{title}{ahead}: paper metrics in label z-units over 7 outputs; pos in mm, rot in degrees", header]
        for name, values in table.items():
            at_step = {m: step_key(m, step) for m in columns}
            cells = (
                f"{values[at_step[m]]:>{w}.4g}" if at_step[m] in values else f"{'-':>{w}}" for m, w in columns.items()
            )
            lines.append(f"{name:<18}" + "".join(cells))
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)
