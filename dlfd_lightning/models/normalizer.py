"""The model part that standardises inputs and targets with the training statistics and maps outputs back.

Its buffers hold the statistics of :func:`~dlfd_lightning.data.stats.fit_stats`, so they travel inside every
checkpoint and a loaded model normalises exactly as it did in training.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor, nn

from dlfd_lightning.core.constants import MIN_STD, POSE_DIM

__all__ = ["MIN_STD", "Normalizer"]


class Normalizer(nn.Module):
    """Standardises inputs and targets and maps model outputs back to poses.

    The target is the labels' residual to a reference prediction (a baseline's, see
    :func:`~dlfd_lightning.data.stats.fit_stats`) divided by its training spread, per horizon step and element;
    an output of zero maps back to the reference exactly.

    Buffers hold the statistics (float64 for the pose and residual, whose interesting digits sit far behind
    the decimal point in mm), plus a flag that says whether they were fitted.

    Args:
        state_dim: length D of a state vector.
        calibration_dim: length C of a view's calibration vector.
        horizon: steps H of the target.
    """

    # buffers, registered in __init__; declared here for the type checker
    state_mean: Tensor
    state_std: Tensor
    residual_std: Tensor
    pose_mean: Tensor
    pose_std: Tensor
    calibration_mean: Tensor
    calibration_std: Tensor
    fitted: Tensor

    def __init__(self, state_dim: int, calibration_dim: int, horizon: int = 1) -> None:
        super().__init__()
        sizes = {"state": state_dim, "pose": POSE_DIM, "calibration": calibration_dim}
        for name, size in sizes.items():
            self.register_buffer(f"{name}_mean", torch.zeros(size, dtype=torch.float64))
            self.register_buffer(f"{name}_std", torch.ones(size, dtype=torch.float64))
        self.register_buffer("residual_std", torch.ones(horizon, POSE_DIM, dtype=torch.float64))
        self.register_buffer("fitted", torch.tensor(False))

    def load_stats(self, stats: Mapping[str, np.ndarray]) -> None:
        """Copy fitted statistics into the buffers (shapes must match)."""
        keys = [f"{name}_{part}" for name in ("state", "pose", "calibration") for part in ("mean", "std")]
        keys.append("residual_std")
        for key in keys:
            buffer: Tensor = getattr(self, key)
            value = torch.as_tensor(stats[key], dtype=torch.float64)
            if value.shape != buffer.shape:
                raise ValueError(
                    f"statistic {key} has shape {tuple(value.shape)}, the model expects {tuple(buffer.shape)}"
                )
            buffer.copy_(value)
        self.fitted.fill_(True)

    @staticmethod
    def _standardise(x: Tensor, mean: Tensor, std: Tensor) -> Tensor:
        safe = torch.where(std > MIN_STD, std, torch.ones_like(std))
        z = (x.to(mean.dtype) - mean) / safe
        return torch.where(std > MIN_STD, z, torch.zeros_like(z))

    def state(self, state: Tensor) -> Tensor:
        """(..., D) raw state -> standardised float32."""
        return self._standardise(state, self.state_mean, self.state_std).float()

    def calibration(self, calibration: Tensor) -> Tensor:
        """(..., C) raw calibration -> standardised float32."""
        return self._standardise(calibration, self.calibration_mean, self.calibration_std).float()

    def target(self, reference: Tensor, next_pose: Tensor) -> Tensor:
        """(B, H, 7) reference and label poses -> (B, H, 7) standardised residual, the regression target (float32)."""
        return self._standardise(next_pose - reference, torch.zeros_like(self.residual_std), self.residual_std).float()

    def residual_scale(self) -> Tensor:
        """(H, 7) the residual's training spread, 0 where it is constant (no residual is predicted there)."""
        return torch.where(self.residual_std > MIN_STD, self.residual_std, torch.zeros_like(self.residual_std))

    def pose_from_output(self, reference: Tensor, output: Tensor) -> Tensor:
        """(B, H, 7) reference and standardised residual -> (B, H, 7) predicted poses (float64, unit quaternion)."""
        pose = reference.to(torch.float64) + output.to(torch.float64) * self.residual_scale()
        quat = nn.functional.normalize(pose[..., :4], dim=-1)
        return torch.cat([quat, pose[..., 4:]], dim=-1)

    def pose_z(self, pose: Tensor) -> Tensor:
        """(B, 7) pose -> (B, 7) in the z-units of the training labels (the paper's reporting units)."""
        return self._standardise(pose, self.pose_mean, self.pose_std)
