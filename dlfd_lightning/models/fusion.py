"""AUG: image features augmented with the robot state and the camera calibration."""

from __future__ import annotations

import itertools

import torch
from torch import Tensor, nn


def mlp(sizes: list[int], final_activation: bool = True) -> nn.Sequential:
    """Linear layers of the given sizes with ReLU between them (and after the last if asked)."""
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(n_in, n_out))
        if final_activation or i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Fusion(nn.Module):
    """Concatenate, per step, projected image features, an MLP of the state and one of the calibration.

    The paper's AUG block: the CNN features of every view, a 15 -> 25 branch for the robot state and a
    15 -> 25 branch for the camera calibration; branch widths are arguments here, and the state or the
    calibration branch is dropped with a width of 0.

    Args:
        image_in: length of the per-step image features (all views concatenated).
        state_in: length D of a state vector.
        calibration_in: V * C, all views' calibration flattened.
        image_features: width of the image projection.
        state_features: width of the state branch (0 disables it: images alone).
        calibration_features: width of the calibration branch (0 disables it).
    """

    def __init__(
        self,
        image_in: int,
        state_in: int,
        calibration_in: int,
        image_features: int = 30,
        state_features: int = 25,
        calibration_features: int = 25,
    ) -> None:
        super().__init__()
        self.image = mlp([image_in, image_features])
        self.state = mlp([state_in, state_features]) if state_features > 0 else None
        self.calibration = mlp([calibration_in, calibration_features]) if calibration_features > 0 else None
        self.out_features = image_features + state_features + calibration_features

    def forward(self, image: Tensor, state: Tensor, calibration: Tensor) -> Tensor:
        """(B, N, Fi), (B, N, D), (B, V, C) -> (B, N, out_features)."""
        parts = [self.image(image)]
        if self.state is not None:
            parts.append(self.state(state))
        if self.calibration is not None:
            calib = self.calibration(calibration.flatten(1))  # (B, Fc): the same for every step
            parts.append(calib[:, None, :].expand(-1, image.shape[1], -1))
        return torch.cat(parts, dim=-1)
