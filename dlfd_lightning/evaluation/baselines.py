"""Predictors that use no learning, the bar every model must clear, at every step of the horizon.

Each maps what the controller knows at t (the measured pose of Arm 2 at t and t-1, and the command it sent at
t-1) to the commands of the next H steps, ``f[t] .. f[t+H-1]``; step ``h`` (1-based) extrapolates ``h`` times:

* ``persistence``: the pose at t, for every step;
* ``constant_velocity``: the pose at t plus ``h`` times the last measured step ``d[t] - d[t-1]``;
* ``last_command``: the command sent at t-1 plus ``h`` times the last measured step. The command leads the
  measured pose (the servo tracks it with a lag), so this is by far the strongest at short horizons.

At t = 0 the previous pose is the current one and no command was sent yet (the window gives the pose at 0),
so all three are persistence there. Quaternions are re-normalised after extrapolation.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from dlfd_lightning.core.constants import POS_SLICE, QUAT_SLICE

Baseline = Callable[[Tensor, Tensor, Tensor, int], Tensor]
"""``(current_pose, previous_pose, last_command, horizon) -> poses``: (..., 7) x 3 -> (..., H, 7)."""


def _extrapolate(start: Tensor, step: Tensor, horizon: int) -> Tensor:
    """(..., 7) start and step -> (..., H, 7) ``start + h * step`` for h = 1 .. H, unit quaternions."""
    h = torch.arange(1, horizon + 1, dtype=start.dtype, device=start.device)[:, None]  # (H, 1)
    pose = start[..., None, :] + h * step[..., None, :]  # (..., H, 7)
    quat = torch.nn.functional.normalize(pose[..., QUAT_SLICE], dim=-1)
    return torch.cat([quat, pose[..., POS_SLICE]], dim=-1)


def persistence(current_pose: Tensor, previous_pose: Tensor, last_command: Tensor, horizon: int) -> Tensor:
    """(..., 7) x 3 -> (..., H, 7): every next command is the current pose."""
    return current_pose[..., None, :].expand(*current_pose.shape[:-1], horizon, current_pose.shape[-1])


def constant_velocity(current_pose: Tensor, previous_pose: Tensor, last_command: Tensor, horizon: int) -> Tensor:
    """(..., 7) x 3 -> (..., H, 7): the current pose plus h times the last measured step."""
    return _extrapolate(current_pose, current_pose - previous_pose, horizon)


def last_command(current_pose: Tensor, previous_pose: Tensor, last_command: Tensor, horizon: int) -> Tensor:
    """(..., 7) x 3 -> (..., H, 7): the command sent at t-1 plus h times the last measured step."""
    return _extrapolate(last_command, current_pose - previous_pose, horizon)


BASELINES: dict[str, Baseline] = {
    "persistence": persistence,
    "constant_velocity": constant_velocity,
    "last_command": last_command,
}
