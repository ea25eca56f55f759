"""The paper's error metrics on predicted poses, as a torchmetrics Metric that reduces across processes.

In z-units of the training labels (the units of the published tables), over all 7 pose elements:
MAE = maximum absolute error, AE = mean absolute error, MSE = mean squared error, E>0.01 = % of elements
whose absolute error exceeds 0.01. In physical units: mean position error (mm, Euclidean) and mean rotation
error (degrees, the angle of the relative rotation).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

from dlfd_lightning.constants import POS_SLICE, QUAT_SLICE

THRESHOLD = 0.01
METRIC_NAMES = ("MAE", "AE", "MSE", "E>0.01", "pos_mm", "rot_deg")


def rotation_error_deg(pred_quat: Tensor, true_quat: Tensor) -> Tensor:
    """(B, 4), (B, 4) quaternions -> (B,) angle of the rotation between them, degrees (sign-invariant)."""
    pred = torch.nn.functional.normalize(pred_quat, dim=-1)
    true = torch.nn.functional.normalize(true_quat, dim=-1)
    cos_half = (pred * true).sum(-1).abs().clamp(max=1.0)
    return torch.rad2deg(2 * torch.acos(cos_half))


class PoseErrors(Metric):
    """Accumulates the paper's metrics and physical pose errors over batches.

    ``update(pred_z, true_z, pred_pose, true_pose)`` takes (B, 7) poses both in label z-units (for the
    paper's metrics) and raw (for mm and degrees).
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

    def __init__(self) -> None:
        super().__init__()
        self.add_state("max_abs", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="max")
        for name in ("sum_abs", "sum_sq", "above", "elements", "sum_pos_mm", "sum_rot_deg", "samples"):
            self.add_state(name, torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred_z: Tensor, true_z: Tensor, pred_pose: Tensor, true_pose: Tensor) -> None:
        """Add a batch of (B, 7) predictions and labels."""
        err = (pred_z - true_z).abs().to(torch.float64)  # (B, 7)
        self.max_abs = torch.maximum(self.max_abs, err.max())
        self.sum_abs += err.sum()
        self.sum_sq += (err**2).sum()
        self.above += (err > THRESHOLD).sum()
        self.elements += err.numel()
        pred_pose, true_pose = pred_pose.to(torch.float64), true_pose.to(torch.float64)
        self.sum_pos_mm += (pred_pose[:, POS_SLICE] - true_pose[:, POS_SLICE]).norm(dim=-1).sum()
        self.sum_rot_deg += rotation_error_deg(pred_pose[:, QUAT_SLICE], true_pose[:, QUAT_SLICE]).sum()
        self.samples += err.shape[0]

    def compute(self) -> dict[str, Tensor]:
        """The metrics of :data:`METRIC_NAMES` over everything seen since the last reset."""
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
