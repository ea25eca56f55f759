"""Predictors that use no learning, the bar every model must clear.

Arm 2 moves about 0.04 mm per sample and its command leads its pose by about one sample, so "the next
command is the current pose" (persistence) and "the last step repeats" (constant velocity) are strong.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor


def persistence(current_pose: Tensor, previous_pose: Tensor) -> Tensor:
    """(..., 7) -> (..., 7): the next commanded pose is the current pose."""
    return current_pose


def constant_velocity(current_pose: Tensor, previous_pose: Tensor) -> Tensor:
    """(..., 7) -> (..., 7): extrapolate the last step (quaternion re-normalised); persistence at t = 0."""
    pose = 2 * current_pose - previous_pose
    quat = torch.nn.functional.normalize(pose[..., :4], dim=-1)
    return torch.cat([quat, pose[..., 4:]], dim=-1)


BASELINES: dict[str, Callable[[Tensor, Tensor], Tensor]] = {
    "persistence": persistence,
    "constant_velocity": constant_velocity,
}
