"""What a task scores at the end of a validation or test epoch: every predictor's metrics, and each trial's.

:class:`StageScores` holds the model's and every baseline's :class:`~dlfd_lightning.evaluation.metrics.PoseErrors`
and the per-trial position errors of each stage, updated on the same batches and labels; its metric states
are not saved in checkpoints (torchmetrics keeps them out of the state dict).
"""

from __future__ import annotations

from typing import cast

import torch
from torch import Tensor, nn

from dlfd_lightning.core import constants as K
from dlfd_lightning.evaluation.baselines import BASELINES
from dlfd_lightning.evaluation.metrics import PoseErrors, TrialErrors, position_error_mm, reported_steps, step_key
from dlfd_lightning.models.normalizer import Normalizer

PREDICTORS = ("model", *BASELINES)
"""The rows of every table: the model, then each baseline."""
STAGES = ("val", "test")


class StageScores(nn.Module):
    """The metrics of every predictor and each trial's errors, per stage, and the last epoch's curves.

    Args:
        horizon: Future commands scored (H).
    """

    def __init__(self, horizon: int) -> None:
        super().__init__()
        self.horizon = horizon
        self.metrics = nn.ModuleDict(
            {stage: nn.ModuleDict({p: PoseErrors(horizon) for p in PREDICTORS}) for stage in STAGES}
        )
        # every window's position errors with its trial: the report of each held-out trial
        self.trial_errors = nn.ModuleDict({stage: TrialErrors(PREDICTORS, horizon) for stage in STAGES})
        self.curves: dict[str, dict[str, dict[str, list[float]]]] = {}
        """Stage -> predictor -> metric -> its value at every step, of the last epoch."""
        self.by_trial: dict[str, dict[int, dict[str, list[float]]]] = {}
        """Stage -> trial -> predictor -> mean position error (mm) at every step, of the last epoch."""

    def metric(self, stage: str, predictor: str) -> PoseErrors:
        """The metric of ``predictor`` in ``stage``."""
        return cast(PoseErrors, cast(nn.ModuleDict, self.metrics[stage])[predictor])

    def update(self, stage: str, batch: dict[str, Tensor], pred_pose: Tensor, normalizer: Normalizer) -> None:
        """Score the model's (B, H, 7) poses and every baseline's on the same batch and labels."""
        true = batch[K.NEXT_POSE]  # (B, H, 7)
        mask = batch[K.TARGET_MASK]  # (B, H)
        true_z = normalizer.pose_z(true)
        known = (batch[K.CURRENT_POSE], batch[K.PREVIOUS_POSE], batch[K.LAST_COMMAND])
        preds = {"model": pred_pose}
        preds.update({name: fn(*known, self.horizon) for name, fn in BASELINES.items()})
        for name, pose in preds.items():
            self.metric(stage, name).update(normalizer.pose_z(pose), true_z, pose, true, mask)
        errors = torch.stack([position_error_mm(preds[p], true) for p in PREDICTORS], dim=1)  # (B, P, H) mm
        cast(TrialErrors, self.trial_errors[stage]).update(batch[K.TRIAL], errors, mask)

    def compute(self, stage: str) -> dict[str, dict[str, float]]:
        """Every predictor's metrics at the reported steps (``{predictor: {name@step: value}}``), then reset.

        Keeps the epoch's curves (every step) and per-trial errors in :attr:`curves` and :attr:`by_trial`.
        """
        table: dict[str, dict[str, float]] = {}
        steps = reported_steps(self.horizon)
        self.curves[stage] = {}
        for name in PREDICTORS:
            metric = self.metric(stage, name)
            # torchmetrics squeezes a one-element result to a scalar: back to (H,)
            values = {k: v.reshape(-1) for k, v in metric.compute().items()}  # {metric: (H,)}
            metric.reset()
            self.curves[stage][name] = {k: v.tolist() for k, v in values.items()}
            table[name] = {step_key(k, s): float(v[s - 1]) for s in steps for k, v in values.items()}
        trial_errors = cast(TrialErrors, self.trial_errors[stage])
        self.by_trial[stage] = trial_errors.compute()
        trial_errors.reset()
        return table
