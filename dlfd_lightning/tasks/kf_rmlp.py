"""KF-RMLP: a self-recurrent MLP trained by an extended Kalman filter on windows of a frozen CNN's latent.

The paper's second stage: the feed-forward CNN is trained first and frozen, its 80-D latent of every step is
the input, and a :class:`~dlfd_lightning.models.rmlp.RecurrentMLP` (one hidden layer of 20 self-recurrent
neurons, 7 outputs) is trained by the :class:`~dlfd_lightning.optim.ekf.ExtendedKalmanFilter` instead of by
gradient descent. The filter's weight covariance ``P`` also gives every prediction a confidence band.

Which weights the filter trains:
    Only the RMLP's. In this package the 80-D latent is the output of the encoder task's AUG
    :class:`~dlfd_lightning.models.fusion.Fusion` (30 image + 25 state + 25 calibration features), so
    :meth:`KFRMLPTask.setup` copies that trained fusion from the checkpoint named by ``data.encoder_ckpt``
    (the checkpoint whose backbone wrote the cached features) and freezes it: the filter sees exactly the
    paper's fixed latent. Training the fusion by EKF as well is no real option: its image projection alone
    has ``V * F * 30`` weights (46 080 for the quickstart F-CNN's 2 x 768 features), whose covariance would
    not fit even node-decoupled (30 blocks of 1537^2 float64 are 570 MB). A random projection instead would
    throw away what the encoder learnt. With the defaults the filter has ``80 * 20 + 2 * 20`` hidden plus
    ``20 * 7 + 7`` output weights, ``n = 1787``, so the global (full-covariance) EKF is the default: ``P``
    is 26 MB of float64.

One training step is one multi-stream update over the batch: the closure runs the RMLP on the batch's fixed
latents, takes the per-window Jacobians with :func:`~dlfd_lightning.models.jacobian.batched_jacobian` in
the filter's weight order, and returns the innovation (standardised target residual minus output) with them;
``self.optimizers().step(closure=closure)`` applies it through Lightning, so its optimizer hooks fire and
the filter's state (``P`` in float64, step and skip counters) is checkpointed and resumed as optimizer state.

Horizon: with ``H`` steps the RMLP has ``7 H`` outputs and one update is a measurement of ``M = 7 H B``
scalars, whose innovation covariance ``S`` is ``(M, M)`` and factored in ``O(M^3)``: keep ``H * batch_size``
small (``H = 1`` and batch 32 give ``M = 224``; ``H = 25`` and batch 4 give 700).

Confidence: the predictive variance of output ``i`` is ``diag(G P G^T)_i + r`` (the linearised variance of
the mean plus the measurement noise the filter would use next: the band of a new label, not only of the
mean), in standardised residual units; times the residual's training spread it is the variance in pose units.
Validation and test are scored by :class:`~dlfd_lightning.tasks.base.PoseTask` unchanged, band included
(``cover95``, ``width_mm``, ``nll`` of :mod:`~dlfd_lightning.evaluation.bands`, raw and once calibrated on the
validation trials); ``predict`` writes each pose's std beside it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Final, cast

import torch
from lightning.pytorch.core.optimizer import LightningOptimizer
from lightning.pytorch.trainer.states import TrainerFn
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from torch import Tensor

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.spec import SpecLike
from dlfd_lightning.datamodules.settings import flatten_settings
from dlfd_lightning.io.encoders import read_fusion
from dlfd_lightning.models.jacobian import batched_jacobian
from dlfd_lightning.models.rmlp import Activation, RecurrentMLP
from dlfd_lightning.optim.ekf import EKFMeasurement, EKFStepResult, ExtendedKalmanFilter
from dlfd_lightning.optim.settings import EKFSettings
from dlfd_lightning.tasks.base import PoseTask
from dlfd_lightning.tasks.settings import KF_FILTER, FusionSettings, coerce, flat_hparams

FUSION_WIDTHS: Final = ("image_features", "state_features", "calibration_features")
"""Hyperparameters of the encoder's task that shape its fusion; this task's must equal them."""


class KFRMLPTask(PoseTask):
    """Self-recurrent MLP trained by an extended Kalman filter on the frozen latent of a CNN encoder.

    Reads windows of cached features ``(B, N, V, F)`` (``DLfDDataModule(encoder_ckpt=...)``, whose spec names
    their ``feature_dim`` and ``encoder_hash``, as for :class:`~dlfd_lightning.tasks.sequence.RecurrentTask`).
    The fusion of features, state and calibration is copied from the encoder's checkpoint at :meth:`setup`
    and kept fixed; the filter trains the RMLP alone (see the module docstring for why). ``predict``
    returns each window's mean pose and its standard deviation.

    Args:
        hidden_sizes: neurons of each self-recurrent hidden layer (the paper: one layer of 20).
        activation: nonlinearity of the hidden neurons.
        fusion: the widths of the fusion (:class:`~dlfd_lightning.tasks.settings.FusionSettings`, or its dict);
            they must be the encoder task's.
        filter: the filter's settings (:class:`~dlfd_lightning.optim.settings.EKFSettings`, or its dict); the
            default is :data:`~dlfd_lightning.tasks.settings.KF_FILTER`, suited to targets of unit variance.
        spec: the data the model is built for (see :class:`PoseTask`; linked from the data); it must serve
            cached features.
        residual_to: the baseline the model corrects (see :class:`PoseTask`).
        init_from: where ``fit`` starts: ``zoo:NAME`` or a checkpoint of this task (see :class:`PoseTask`).

    Raises:
        ValueError: If the data serves no features (``feature_dim < 1``), or on invalid RMLP sizes or filter
            settings.
    """

    gives_band = True
    SETTINGS: ClassVar[Mapping[str, type[Any]]] = {"fusion": FusionSettings, "filter": EKFSettings}
    fusion_loaded: Tensor  # buffer: whether the fusion holds the encoder's trained weights

    def __init__(
        self,
        hidden_sizes: Sequence[int] = (20,),
        activation: Activation = "tanh",
        fusion: FusionSettings = FusionSettings(),
        filter: EKFSettings = KF_FILTER,
        spec: SpecLike | None = None,
        residual_to: str = "last_command",
        init_from: str | None = None,
    ) -> None:
        super().__init__(spec, residual_to, init_from)
        if not self.spec.serves_features:
            raise ValueError(
                "KFRMLPTask reads cached features: give --data.frames.encoder_ckpt ENCODER.ckpt (the trained CNN whose "
                "features and fusion it uses)"
            )
        fusion = coerce(fusion, FusionSettings(), "fusion")
        self.ekf_settings = coerce(filter, KF_FILTER, "filter")
        self.fusion_settings = fusion
        self.save_hyperparameters()
        self.automatic_optimization = False  # the filter updates the weights itself, from the closure's Jacobian
        self.fusion = self.make_fusion(
            self.spec.feature_dim, fusion.image_features, fusion.state_features, fusion.calibration_features
        ).requires_grad_(False)
        self.register_buffer("fusion_loaded", torch.tensor(False))
        self.rmlp = RecurrentMLP(self.fusion.out_features, hidden_sizes, self.num_outputs, activation)
        self.start_at_reference(self.rmlp)
        self._new_filter()  # validates the filter settings now rather than when fit starts
        # The optimizer state that goes with the weights held outside fit (from a checkpoint or the end of
        # fit): test and predict have no optimizer, but their confidence bands need its P.
        self._filter_state: dict[str, Any] | None = None
        self._eval_filter: ExtendedKalmanFilter | None = None

    # Model -------------------------------------------------------------------------------------------------
    def latent(self, batch: dict[str, Tensor]) -> Tensor:
        """(batch dict) -> (B, N, L) the fixed per-step latent the RMLP reads (L = 80 with the defaults)."""
        return self.fuse(batch[K.IMAGES].flatten(2).float(), batch)  # (B, N, V*F) cached features -> (B, N, L)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """(batch dict) -> (B, H, 7) standardised residual."""
        return self.as_steps(self.rmlp(self.latent(batch), batch[K.PAD_MASK]))

    def load_fusion(self, checkpoint: str | Path) -> None:
        """Copy the trained fusion of an encoder task's checkpoint into this task, frozen.

        :meth:`setup` calls this with the data's ``encoder_ckpt`` unless the fusion is loaded already (a
        checkpoint of this task carries it).

        Args:
            checkpoint: a Lightning checkpoint of a task with an image encoder and a fusion (e.g. the
                ``last.ckpt`` of an F-CNN fit).

        Raises:
            CheckpointError: If the file is unreadable (see :func:`~dlfd_lightning.io.checkpoints.read_checkpoint`),
                holds no fusion, or one of other widths or input sizes than this task's.
        """
        state, statistics, hparams = read_fusion(checkpoint)
        theirs = {k: flat_hparams(hparams).get(k) for k in FUSION_WIDTHS}
        ours = {k: getattr(self.fusion_settings, k) for k in FUSION_WIDTHS}
        if theirs != ours:
            fix = " ".join(f"--model.init_args.{k} {v}" for k, v in theirs.items())
            raise CheckpointError(
                f"encoder_ckpt {checkpoint} has a fusion of widths {theirs}, this KFRMLPTask {ours}; the RMLP reads "
                f"the encoder's latent, so set {fix}"
            )
        try:
            self.fusion.load_state_dict(state, strict=True)
        except RuntimeError as err:  # same widths, other inputs: state_dim (include_arm1) or calibration size
            raise CheckpointError(
                f"encoder_ckpt {checkpoint}: its fusion does not fit this data's inputs (state_dim "
                f"{self.spec.state_dim}, calibration {self.spec.num_views} x {self.spec.calibration_dim}); serve "
                f"the data the encoder was trained on ({err})"
            ) from err
        self.fusion_loaded.fill_(True)
        self._warn_other_statistics(checkpoint, statistics)

    def _warn_other_statistics(self, checkpoint: str | Path, statistics: dict[str, Tensor]) -> None:
        """Warn when the encoder's fusion learnt on inputs standardised otherwise than this task's data."""
        if not bool(self.normalizer.fitted):
            return
        names = ("state_mean", "state_std", "calibration_mean", "calibration_std")
        for name in names:
            theirs = statistics.get(name)
            ours = getattr(self.normalizer, name)
            if theirs is None or theirs.shape != ours.shape or not torch.allclose(theirs.to(ours), ours):
                rank_zero_warn(
                    f"encoder_ckpt {checkpoint} standardised its inputs with other statistics ({name}) than this "
                    "data's training trials: the latent is not exactly the encoder's. Use the encoder's split."
                )
                return

    # Filter ------------------------------------------------------------------------------------------------
    def filter_settings(self) -> EKFSettings:
        """The filter's settings (the ``filter`` group)."""
        return self.ekf_settings

    def _new_filter(self) -> ExtendedKalmanFilter:
        """A fresh filter over the RMLP (one group per layer, so every mode applies), at ``P0 = p0 I``."""
        return ExtendedKalmanFilter(self.rmlp.layer_param_groups(), self.filter_settings())

    def configure_optimizers(self) -> ExtendedKalmanFilter:
        """The extended Kalman filter over the RMLP's weights (the fusion is fixed)."""
        ekf = self._new_filter()
        n = ekf.num_weights
        size = f"; P is {n * n * 8e-6:.0f} MB of float64" if ekf.mode == "global" else ""
        rank_zero_info(f"KF-RMLP: EKF mode {ekf.mode!r} over n = {n} weights{size}")
        return ekf

    def _live_filter(self) -> ExtendedKalmanFilter:
        optimizer = cast(LightningOptimizer, self.optimizers())
        return cast(ExtendedKalmanFilter, optimizer.optimizer)

    def covariance_filter(self) -> ExtendedKalmanFilter:
        """The filter whose ``P`` belongs to the weights the model holds now.

        During fit the trainer's optimizer; otherwise the filter state of the checkpoint the model was last
        loaded from, or of the end of its last fit, whichever came later; a model that has neither gets the
        prior ``P0`` (wide bands: it has learnt nothing).

        Returns:
            The filter; use its :meth:`~ExtendedKalmanFilter.predictive_variance`.
        """
        trainer = self._trainer
        if trainer is not None and trainer.state.fn == TrainerFn.FITTING:
            return self._live_filter()
        if self._eval_filter is None:
            self._eval_filter = self._new_filter()
            if self._filter_state is not None:
                self._eval_filter.load_state_dict(self._filter_state)
        return self._eval_filter

    def predictive_std(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Outputs and their predictive standard deviations, ``sqrt(diag(G P G^T) + r)``.

        Args:
            batch: a batch dict of feature windows.

        Returns:
            ``(output, std)``, both ``(B, H, 7)`` in standardised residual units (``std`` float64).
        """
        ekf = self.covariance_filter()
        latent = self.latent(batch)  # (B, N, L)
        # written-out backpropagation rather than torch.func: no autograd (Lightning evaluates under inference
        # mode) and traceable into an exported graph; its columns are the filter's (layer_param_groups order)
        output, jacobian = self.rmlp.weight_jacobian(latent, batch[K.PAD_MASK])  # (B, H*7), (B, H*7, n)
        variance = ekf.predictive_variance(jacobian)  # (B, H*7) float64
        return self.as_steps(output), self.as_steps(variance.sqrt())

    def pose_std(self, std: Tensor) -> Tensor:
        """(B, H, 7) std in standardised residual units -> (B, H, 7) in pose units (mm for the position).

        Linear in the position; for the quaternion it is the spread before re-normalisation (zero where the
        residual is constant in training, as the orientation's is).
        """
        return std.to(torch.float64) * self.normalizer.residual_scale()  # (H, 7), as pose_from_output

    # Steps -------------------------------------------------------------------------------------------------
    def on_fit_start(self) -> None:
        """Refuse a fusion that is not the encoder's: the latent would be random."""
        if not bool(self.fusion_loaded):
            raise ValueError(
                "KFRMLPTask: the fusion holds no trained weights; fit with DLfDDataModule(encoder_ckpt=...) (it "
                "copies the encoder's fusion at setup) or call load_fusion(ENCODER.ckpt) first"
            )

    def setup(self, stage: str) -> None:
        """Normalisation statistics and data checks as for every task, then the encoder's fusion."""
        super().setup(stage)
        datamodule = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        hparams = getattr(datamodule, "hparams", None) if datamodule is not None else None
        path = flatten_settings(hparams).get("encoder_ckpt") if hparams is not None else None  # frames.encoder_ckpt
        if path is not None and not bool(self.fusion_loaded):
            # before a checkpoint (if any) is restored: its own fusion, the same weights, then replaces these
            self.load_fusion(path)

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        """One multi-stream EKF update on the batch; logs the a-priori loss and the filter's diagnostics."""
        optimizer = cast(LightningOptimizer, self.optimizers())
        ekf = cast(ExtendedKalmanFilter, optimizer.optimizer)
        with torch.no_grad():
            latent = self.latent(batch)  # (B, N, L): fixed, so computed once, outside the Jacobian
            target = self.target(batch).flatten(1)  # (B, H*7)
            # a label past the trial's end is no measurement: a zero Jacobian row and innovation leave P and
            # the weights as they are (its row of S is r alone, uncoupled from the others)
            exists = batch[K.TARGET_MASK].repeat_interleave(K.POSE_DIM, dim=1)  # (B, H*7)
        pad_mask = batch[K.PAD_MASK]  # (B, N)

        def closure() -> EKFMeasurement:
            output, jacobian = batched_jacobian(self.rmlp, latent, pad_mask, params=ekf.params)  # (B, H*7), (B, H*7, n)
            innovation = torch.where(exists, target - output, 0.0)  # (B, H*7)
            jacobian = torch.where(exists[..., None], jacobian, 0.0)
            counted = exists.sum()
            if self.trainer.world_size > 1:
                # one filter for all processes: every rank applies the same multi-stream update to the
                # measurements of all ranks' batches (stacked in rank order), so P and the weights stay equal
                innovation = cast(Tensor, self.all_gather(innovation)).flatten(0, 1)  # (W*B, H*7)
                jacobian = cast(Tensor, self.all_gather(jacobian)).flatten(0, 1)  # (W*B, H*7, n)
                counted = cast(Tensor, self.all_gather(counted)).sum()
            loss = innovation.square().sum() / counted.clamp(min=1)
            return EKFMeasurement(innovation, jacobian, loss=loss)

        result = cast(EKFStepResult, optimizer.step(closure=closure))
        batch_size = target.shape[0]
        state = ekf.state[ekf.params[0]]
        self.log("train/skipped", float(state["skipped"]), batch_size=batch_size)  # updates skipped so far
        self.log("train/trace_p", result.trace_p.float(), batch_size=batch_size)
        loss = cast(Tensor, result.loss)
        if not result.skipped:  # a skipped batch's values are NaN and would poison the epoch means
            self.log("train/loss", loss, batch_size=batch_size, prog_bar=True)
            self.log("train/innovation_norm", result.innovation_norm.float(), batch_size=batch_size)
            # per scalar measurement: 1 on average when P and r are consistent with the errors
            self.log("train/nis", (result.nis / result.num_outputs).float(), batch_size=batch_size)
        return loss

    def on_train_end(self) -> None:
        """Keep the final filter state: a test or predict of these weights without a checkpoint needs its P."""
        self._filter_state = self._live_filter().state_dict()
        self._eval_filter = None

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Checks of every task; keep the checkpoint's filter state for confidence bands outside fit."""
        super().on_load_checkpoint(checkpoint)
        states = checkpoint.get("optimizer_states") or []
        if states:
            self._filter_state = states[0]
            self._eval_filter = None

    def prediction_optimizer_state(self) -> dict[str, Any] | None:
        """The filter state of the weights the model holds (its ``P`` gives the band); None before any fit."""
        return self._filter_state

    def output_and_std(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The (B, H, 7) standardised output and its (B, H, 7) predictive std in pose units (:meth:`predictive_std`).

        Validation and test outside fit, and predict, run the RMLP once with its Jacobian for both.
        """
        output, std = self.predictive_std(batch)  # (B, H, 7), (B, H, 7) standardised
        return output, self.pose_std(std)
