"""The paper's error metrics on predicted poses, as a torchmetrics Metric that reduces across processes.

In z-units of the training labels (the units of the published tables), over all 7 pose elements:
MAE = maximum absolute error, AE = mean absolute error, MSE = mean squared error, E>0.01 = % of elements
whose absolute error exceeds 0.01. In physical units: mean position error (mm, Euclidean) and mean rotation
error (degrees, the angle of the relative rotation). Every metric is kept per step of the horizon: step h
scores the predictions of ``f[t+h-1]``, over the labels that exist (a window near a trial's end has fewer).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from dlfd_lightning.core.constants import POS_SLICE, QUAT_SLICE

# defined in core (the zoo's registry names its figures by them without torch); most callers import them from here
from dlfd_lightning.core.metric_names import split_step_key as split_step_key
from dlfd_lightning.core.metric_names import step_key as step_key

THRESHOLD = 0.01
METRIC_NAMES = ("MAE", "AE", "MSE", "E>0.01", "pos_mm", "rot_deg")
REPORTED_STEPS = (1, 5, 10, 25)
"""Horizon steps the tables and JSON files show (those within the horizon, and always its last step)."""


def reported_steps(horizon: int) -> list[int]:
    """The 1-based horizon steps a report shows for a target of ``horizon`` steps."""
    return sorted({s for s in REPORTED_STEPS if s <= horizon} | {horizon})


def position_error_mm(pred_pose: Tensor, true_pose: Tensor) -> Tensor:
    """(...) Euclidean distance (mm, float64) between the positions of (..., 7) poses."""
    return (pred_pose[..., POS_SLICE].double() - true_pose[..., POS_SLICE].double()).norm(dim=-1)


def rotation_error_deg(pred_quat: Tensor, true_quat: Tensor) -> Tensor:
    """(..., 4), (..., 4) quaternions -> (...) angle of the rotation between them, degrees (sign-invariant)."""
    pred = torch.nn.functional.normalize(pred_quat, dim=-1)
    true = torch.nn.functional.normalize(true_quat, dim=-1)
    cos_half = (pred * true).sum(-1).abs().clamp(max=1.0)
    return torch.rad2deg(2 * torch.acos(cos_half))


class PoseErrors(Metric):
    """Accumulates the paper's metrics and physical pose errors over batches, per horizon step.

    ``update(pred_z, true_z, pred_pose, true_pose, mask)`` takes (B, H, 7) poses both in label z-units (for
    the paper's metrics) and raw (for mm and degrees), and the (B, H) mask of the labels that exist.

    Args:
        horizon: steps H.
    """

    full_state_update = False
    higher_is_better = False
    # states, registered by add_state; declared here for the type checker
    max_abs: Tensor
    sum_abs: Tensor
    sum_sq: Tensor
    above: Tensor
    elements: Tensor
    sum_pos_mm: Tensor
    sum_rot_deg: Tensor
    samples: Tensor

    def __init__(self, horizon: int = 1) -> None:
        super().__init__()
        self.horizon = horizon
        zeros = torch.zeros(horizon, dtype=torch.float64)  # (H,): one accumulator per step
        self.add_state("max_abs", zeros.clone(), dist_reduce_fx="max")
        for name in ("sum_abs", "sum_sq", "above", "elements", "sum_pos_mm", "sum_rot_deg", "samples"):
            self.add_state(name, zeros.clone(), dist_reduce_fx="sum")

    def update(self, pred_z: Tensor, true_z: Tensor, pred_pose: Tensor, true_pose: Tensor, mask: Tensor) -> None:
        """Add a batch of (B, H, 7) predictions and labels; only the (B, H) ``mask``ed labels count."""
        if pred_z.shape[1:] != (self.horizon, 7) or mask.shape != pred_z.shape[:2]:
            raise ValueError(
                f"PoseErrors(horizon={self.horizon}) takes (B, {self.horizon}, 7) poses and a (B, {self.horizon}) "
                f"mask, got {tuple(pred_z.shape)} and {tuple(mask.shape)}"
            )
        # where, not a product: whatever was predicted for a label that does not exist must not count
        err = torch.where(mask[..., None], (pred_z - true_z).abs().to(torch.float64), 0.0)  # (B, H, 7)
        self.max_abs = torch.maximum(self.max_abs, err.amax(dim=(0, 2)))
        self.sum_abs += err.sum(dim=(0, 2))
        self.sum_sq += (err**2).sum(dim=(0, 2))
        self.above += (err > THRESHOLD).sum(dim=(0, 2))
        counted = mask.sum(dim=0)  # (H,): the labels that exist at each step
        self.elements += 7 * counted
        pred_pose, true_pose = pred_pose.to(torch.float64), true_pose.to(torch.float64)
        pos = position_error_mm(pred_pose, true_pose)  # (B, H)
        rot = rotation_error_deg(pred_pose[..., QUAT_SLICE], true_pose[..., QUAT_SLICE])  # (B, H)
        self.sum_pos_mm += torch.where(mask, pos, 0.0).sum(dim=0)
        self.sum_rot_deg += torch.where(mask, rot, 0.0).sum(dim=0)
        self.samples += counted

    def compute(self) -> dict[str, Tensor]:
        """The metrics of :data:`METRIC_NAMES` over everything seen since the last reset, each (H,)."""
        elements = self.elements.clamp(min=1)
        samples = self.samples.clamp(min=1)
        return {
            "MAE": self.max_abs,
            "AE": self.sum_abs / elements,
            "MSE": self.sum_sq / elements,
            "E>0.01": 100 * self.above / elements,
            "pos_mm": self.sum_pos_mm / samples,
            "rot_deg": self.sum_rot_deg / samples,
        }


class TrialErrors(Metric):
    """Mean position error (mm) of several predictors on each trial, per horizon step: where a model fails.

    A figure pooled over the held-out trials hides a trial unlike the training ones (on the real data,
    validation trial 42, whose tissue arm hardly moves, costs a model more than the four others gain); this
    keeps every window's errors with its trial, across processes, and groups them at :meth:`compute`.
    ``update(trials, errors, mask)`` takes the (B,) trial ids of the windows, their (B, P, H) position
    errors (P predictors, in the order given) and the (B, H) mask of the labels that exist.

    Args:
        predictors: the names of the P predictors, in the order of ``errors``' second axis.
        horizon: steps H.
    """

    full_state_update = False
    higher_is_better = False
    trials: list[Tensor]
    errors: list[Tensor]
    mask: list[Tensor]

    def __init__(self, predictors: tuple[str, ...], horizon: int = 1) -> None:
        super().__init__()
        self.predictors = predictors
        self.horizon = horizon
        for name in ("trials", "errors", "mask"):
            self.add_state(name, [], dist_reduce_fx="cat")

    def update(self, trials: Tensor, errors: Tensor, mask: Tensor) -> None:
        """Add a batch: (B,) trial ids, (B, P, H) position errors (mm), (B, H) mask of existing labels."""
        if errors.shape[1:] != (len(self.predictors), self.horizon) or mask.shape != (errors.shape[0], self.horizon):
            raise ValueError(
                f"TrialErrors takes (B, {len(self.predictors)}, {self.horizon}) errors and a (B, {self.horizon}) "
                f"mask, got {tuple(errors.shape)} and {tuple(mask.shape)}"
            )
        self.trials.append(trials.reshape(-1).long())
        self.errors.append(torch.where(mask[:, None], errors.to(torch.float64), 0.0))
        self.mask.append(mask.bool())

    def compute(self) -> dict[int, dict[str, list[float]]]:
        """``{trial: {"windows": (H,) label counts, predictor: (H,) mean error}}``, the lists by step 1 .. H.

        A step with no label in a trial (its windows all end too close to its end) has a NaN mean.
        """
        # a list of batches in one process; after a sync over processes, their concatenation
        if isinstance(self.trials, list) and not self.trials:
            return {}
        trials, errors, mask = (dim_zero_cat(s) for s in (self.trials, self.errors, self.mask))  # (S,) (S,P,H) (S,H)
        out: dict[int, dict[str, list[float]]] = {}
        for trial in torch.unique(trials).tolist():
            rows = trials == trial
            counts = mask[rows].sum(dim=0).to(torch.float64)  # (H,)
            means = errors[rows].sum(dim=0) / counts  # (P, H): NaN where a step has no label
            out[int(trial)] = {"windows": counts.tolist(), **dict(zip(self.predictors, means.tolist(), strict=True))}
        return out
