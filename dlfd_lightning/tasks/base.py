"""The LightningModule base every task shares: a thin set of hooks over the data contract, loss and scoring.

A concrete task builds its model from :attr:`PoseTask.spec` (the builders of
:class:`~dlfd_lightning.tasks.parts.ModelParts`) and implements :meth:`PoseTask.forward` (a batch dict ->
(B, H, 7) standardised residual to the reference baseline). What decides how a result is measured lives in
its own modules, once: augmentation (:mod:`.augmentation`), checkpoint compatibility (:mod:`.compat`), the
scores of a stage (:mod:`.scoring`) and its report (:mod:`.reporting`).
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.cli import OptimizerCallable
from lightning.pytorch.trainer.states import TrainerFn
from lightning.pytorch.utilities import rank_zero_info
from torch import Tensor

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.distributed import report_folder
from dlfd_lightning.core.spec import DataSpec, SpecLike
from dlfd_lightning.data.sampling import seed_batch
from dlfd_lightning.evaluation.bands import Bands
from dlfd_lightning.evaluation.baselines import BASELINES
from dlfd_lightning.evaluation.metrics import reported_steps
from dlfd_lightning.evaluation.online import OnlineRule
from dlfd_lightning.models.augment import FrameAugment
from dlfd_lightning.models.normalizer import Normalizer
from dlfd_lightning.tasks.augmentation import CommandOffset, augment_batch
from dlfd_lightning.tasks.compat import CheckpointCompat
from dlfd_lightning.tasks.loss import check_loss_kind, pose_loss
from dlfd_lightning.tasks.online_settings import OnlineSettings
from dlfd_lightning.tasks.parts import ModelParts
from dlfd_lightning.tasks.reporting import log_stage_figures, report_stage
from dlfd_lightning.tasks.scoring import StageScores


def adam(params: Any) -> torch.optim.Optimizer:
    """The default optimiser of the gradient-trained tasks: Adam with the paper's learning rate."""
    return torch.optim.Adam(params, lr=1e-3)


class PoseTask(ModelParts, CheckpointCompat, pl.LightningModule):
    """Predict the next H commanded poses of Arm 2 from a window of views and robot state.

    The model's output is its correction to a baseline (``residual_to``), divided by the correction's spread
    on the training trials; its last layer starts at zero (:meth:`start_at_reference`), so the untrained
    model is that baseline exactly and training can only start from the bar it has to clear.

    Args:
        spec: The data the model is built for: a :class:`~dlfd_lightning.core.spec.DataSpec` or its dict; None
            takes the default spec. The CLI links it from the DataModule; it is saved in every checkpoint as
            plain data, so a mismatch is refused when the model meets other data.
        residual_to: The baseline the model corrects: ``last_command`` (the default and the strongest),
            ``constant_velocity`` or ``persistence`` (:data:`~dlfd_lightning.evaluation.baselines.BASELINES`).
        init_from: Where ``fit`` starts: a zoo entry (``zoo:NAME``) or a task checkpoint of this class, built
            for the same data spec, loaded at the fit's setup (a resumed ``--ckpt_path`` then replaces it).

    Raises:
        ValueError: For an unknown ``residual_to``.
    """

    optimizer: OptimizerCallable | None = None
    """The optimiser factory of a gradient-trained task (see :meth:`configure_optimizers`)."""
    loss_kind: str = "mse"
    """One of :data:`~dlfd_lightning.tasks.loss.LOSSES`: the pose loss of a gradient-trained task."""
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
        self.init_from = init_from  # loaded at setup (load_initial_weights), so a resumed checkpoint wins
        self._initialised = False
        self.augment: FrameAugment | None = None  # a task that reads frames sets its own (make_augment)
        self.command_offset = CommandOffset(0.0, ())  # see use_command_offset_augment
        self.normalizer = Normalizer(self.spec.state_dim, self.spec.calibration_dim, self.spec.horizon)
        self.scores = StageScores(self.spec.horizon)
        # a task with a spread: its band's calibration (saved in the checkpoint) and band metrics
        self.bands: Bands | None = Bands(self.spec.horizon) if self.gives_band else None
        # the online rule chosen when the fit ends (saved in the checkpoint): see online_rule
        self.online_settings = OnlineSettings(self.spec.horizon)

    # Hooks a concrete task provides ----------------------------------------------------------------------
    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """(batch dict) -> (B, H, 7) predicted residual to the reference, standardised."""
        raise NotImplementedError

    def output_and_std(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """A task with :attr:`gives_band`: the (B, H, 7) standardised output and its raw std in pose units."""
        raise NotImplementedError(f"{type(self).__name__} gives no predictive spread")

    def output_and_auxiliary_losses(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """The (B, H, 7) output and any weighted auxiliary losses by name, from one pass (none here)."""
        return self(batch), {}

    def extra_metrics(self, stage: str) -> dict[str, float]:
        """Further metrics of the model at the end of a ``val`` or ``test`` epoch, logged and tabled; none here."""
        return {}

    def prediction_optimizer_state(self) -> dict[str, Any] | None:
        """The optimizer state the predictions need, stored in a zoo entry (KF-RMLP's filter); None here."""
        return None

    def online_rule(self) -> OnlineRule:
        """The online rule shipped with the model (the gate, the adaptation; kind ``none`` until one is chosen)."""
        return self.online_settings.rule()

    # Settings a task's __init__ calls ------------------------------------------------------------------------
    def use_command_offset_augment(self, std: float) -> None:
        """Shift every command of a training window by one random offset of ``std`` mm (0: none; see CommandOffset)."""
        self.command_offset = CommandOffset.for_spec(self.spec, std)

    def use_loss(self, loss: str) -> None:
        """Train with the pose loss ``loss`` (``mse`` or ``l1``, see :func:`~dlfd_lightning.tasks.loss.pose_loss`)."""
        check_loss_kind(loss)
        self.loss_kind = loss

    def augmented(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The training batch with its frames and commands augmented (a new dict), or the batch itself."""
        return augment_batch(batch, self.augment, self.command_offset)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        """The injected optimiser factory over all parameters."""
        if self.optimizer is None:
            raise NotImplementedError(f"{type(self).__name__} sets no optimizer and does not override it")
        return self.optimizer(self.parameters())

    # Data contract -----------------------------------------------------------------------------------------------
    def setup(self, stage: str) -> None:
        """Start from ``init_from`` (fit only), check the data's spec, take its statistics unless loaded ones."""
        if stage == "fit" and self.init_from is not None and not self._initialised:
            self.load_initial_weights(self.init_from)
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if datamodule is None:
            return
        self.check_data_compatible(datamodule)
        statistics = getattr(datamodule, "statistics", None)
        if not bool(self.normalizer.fitted) and callable(statistics):
            self.normalizer.load_stats(statistics(self.residual_to))

    # Poses, targets and loss -------------------------------------------------------------------------------
    def reference(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, H, 7) the ``residual_to`` baseline's poses for the batch: what a zero output predicts."""
        known = (batch[K.CURRENT_POSE], batch[K.PREVIOUS_POSE], batch[K.LAST_COMMAND])
        return BASELINES[self.residual_to](*known, self.spec.horizon)

    def predict_pose(self, batch: dict[str, Tensor], output: Tensor) -> Tensor:
        """(B, H, 7) standardised output -> (B, H, 7) predicted poses (float64)."""
        return self.normalizer.pose_from_output(self.reference(batch), output)

    def target(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, H, 7) the standardised residual of the batch's labels to the reference: the regression target."""
        return self.normalizer.target(self.reference(batch), batch[K.NEXT_POSE])

    def loss_mask(self, batch: dict[str, Tensor]) -> Tensor:
        """(B, H, 7) what the loss counts: labels that exist, in elements whose residual varies in training."""
        return batch[K.TARGET_MASK][..., None] & (self.normalizer.residual_scale() > 0)

    def pose_loss(self, output: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """The pose loss of the (B, H, 7) output (see :func:`~dlfd_lightning.tasks.loss.pose_loss`)."""
        return pose_loss(output, self.target(batch), self.loss_mask(batch), self.loss_kind, type(self).__name__)

    # The step loop ---------------------------------------------------------------------------------------------
    def scores_band(self, stage: str) -> bool:
        """Whether ``stage`` scores the band: a task with a spread, outside fit's own validation (it may cost)."""
        fitting = self._trainer is not None and self.trainer.state.fn == TrainerFn.FITTING
        return self.bands is not None and stage in ("val", "test") and not fitting

    def _shared_step(self, batch: dict[str, Tensor], stage: str) -> Tensor:
        if stage == "train":
            batch = self.augmented(batch)
        std: Tensor | None = None
        auxiliary: dict[str, Tensor] = {}
        if self.scores_band(stage):
            output, std = self.output_and_std(batch)  # (B, H, 7), (B, H, 7) pose units
        else:
            output, auxiliary = self.output_and_auxiliary_losses(batch)  # (B, H, 7), {name: ()}
        loss = self.pose_loss(output, batch)
        # {stage}/loss stays the pose loss alone, its epoch value the mean over every counted element (each batch
        # weighted by its count), summed over the processes in evaluation: one figure, whatever the batches
        evaluating, counted = stage != "train", int(self.loss_mask(batch).sum())
        self.log(f"{stage}/loss", loss, batch_size=max(counted, 1), prog_bar=stage != "test", sync_dist=evaluating)
        for name, value in auxiliary.items():
            self.log(f"{stage}/{name}", value, batch_size=output.shape[0], sync_dist=evaluating)
            loss = loss + value
        if evaluating:
            pose = self.predict_pose(batch, output)  # (B, H, 7)
            if std is not None and self.bands is not None:
                reference = self.reference(batch)
                self.bands.update(stage, pose, std, batch[K.NEXT_POSE], batch[K.TARGET_MASK], reference, batch[K.TRIAL])
                pose = self.bands.defer(pose, reference, self.bands.band_std(std))  # the model itself once chosen
            self.update_metrics(stage, batch, pose)
        return loss

    def update_metrics(self, stage: str, batch: dict[str, Tensor], pred_pose: Tensor) -> None:
        """Score the model's (B, H, 7) poses and every baseline's on the same batch and labels."""
        self.scores.update(stage, batch, pred_pose, self.normalizer)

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

    def predict_step(self, batch: dict[str, Tensor], batch_idx: int, dataloader_idx: int = 0) -> dict[str, Tensor]:
        """The (B, H, 7) poses of every window with its trial and sample; a banded task adds each pose's std.

        ``dataloader_idx``: which of ``split.predict``'s splits the batch is from (the trial tells it too).

        The poses are the model's: an online rule (:meth:`online_rule`) needs each trial's record, so the
        writer applies it once every window is in (:class:`~dlfd_lightning.training.callbacks.PredictionWriter`).
        For it, a task with a rule passes on the batch's labels, masks and ``last_command`` poses.
        """
        out = {K.TRIAL: batch[K.TRIAL], K.TIME: batch[K.TIME]}
        if K.NEXT_POSE in batch and self.online_rule().kind != "none":
            known = (batch[K.CURRENT_POSE], batch[K.PREVIOUS_POSE], batch[K.LAST_COMMAND])
            out[K.NEXT_POSE], out[K.TARGET_MASK] = batch[K.NEXT_POSE], batch[K.TARGET_MASK]
            out[K.LAST_COMMAND] = BASELINES["last_command"](*known, self.spec.horizon)  # (B, H, 7)
        if self.bands is None:
            return {**out, K.PRED_POSE: self.predict_pose(batch, self(batch))}
        output, std = self.output_and_std(batch)  # (B, H, 7), (B, H, 7)
        std = self.bands.band_std(std)
        pose = self.bands.defer(self.predict_pose(batch, output), self.reference(batch), std)
        return {**out, K.PRED_POSE: pose, K.PRED_STD: std}

    def on_validation_epoch_end(self) -> None:
        """Log the validation metrics; print and write them after ``validate`` (in fit they'd repeat each epoch)."""
        table = self._log_metrics("val")
        if self.bands is not None and self.bands.fit_on_validation:  # a calibration run: fit the band, no table
            scale = self.bands.finish_fit()
            if scale is not None:
                factors = [[round(float(v), 3) for v in row] for row in scale[:, K.POS_SLICE]]
                rank_zero_info(f"band calibrated on the validation trials; position factors by step: {factors}")
            return
        drawn = None
        if self.trainer.state.fn == TrainerFn.VALIDATING:
            drawn = report_stage(table, "val", self.scores, self.residual_to, report_folder(self.trainer))
        if not self.trainer.sanity_checking:  # the plots of every validation epoch, as images in TensorBoard
            log_stage_figures(self.trainer, "val", self.scores, self.residual_to, drawn)

    def on_test_epoch_end(self) -> None:
        """Log the test metrics and report them, the model beside the baselines."""
        report_stage(self._log_metrics("test"), "test", self.scores, self.residual_to, report_folder(self.trainer))

    def _log_metrics(self, stage: str) -> dict[str, dict[str, float]]:
        """Compute, reset and log every predictor's metrics at the reported steps, with the model's extras."""
        table = self.scores.compute(stage)
        extras = self.extra_metrics(stage)
        if self.bands is not None and self.scores_band(stage):
            extras.update(self.bands.compute(stage, reported_steps(self.spec.horizon)))
        table["model"].update({key: float(value) for key, value in extras.items()})
        for name, values in table.items():
            for key, value in values.items():
                # from states summed over the processes: equal on every one (their mean is exact)
                self.log(f"{stage}/{name}/{key}", float(value), sync_dist=True)
        return table
