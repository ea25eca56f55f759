"""What a streaming policy refuses before a sample touches its trial, and the errors that name it (numpy only).

A control loop meets faults a recorded trial never shows: a NaN or an inf in one field of the kinematics, a
dropped camera frame, a zero quaternion, a command that jumps. Each is refused here, before anything of the
sample is kept, with a :class:`RefusedSample` that names the field or view, the sample and what is wrong; a model
that answers a value that is not finite from checked inputs raises :class:`NonFiniteOutput`, naming the graph.
Both are :class:`StepError`: the sample left nothing behind, and
:meth:`~dlfd_lightning.apps.deploy.stream.StreamingPolicy.skip` goes on (docs/deployment.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Final

import numpy as np

from dlfd_lightning.core.errors import CheckpointError, DatasetError

MAX_STEP_MM: Final = 10.0
"""The farthest, in mm, an arm's measured position may move between two samples, and the command sent at t-1 may lie
from Arm 2's position at t. d-lfd's largest are 0.56 mm (Arm 2), 1.7 mm (Arm 1) and 0.36 mm (the command); a
trial's whole motion is about 10 mm. Farther is a glitch of the stream (a pose of another frame or unit, a trial
begun without ``reset()``), which the model never met in training."""
UNIT_TOLERANCE: Final = 0.01
"""How far a quaternion's norm may be from 1 (recorded ones are within 1e-15; a zero quaternion is a glitch)."""
FIELDS: Final = (("arm2_pose", 7), ("arm2_joints", 6), ("arm1_pose", 7), ("arm1_joints", 6), ("last_command", 7))
"""A :class:`~dlfd_lightning.apps.deploy.stream.Measurement`'s fields and their sizes."""
POSE_PARTS: Final = ("quaternion x", "quaternion y", "quaternion z", "quaternion w", "x (mm)", "y (mm)", "z (mm)")
GO_ON: Final = "nothing of the sample was kept: call skip() to go on"


class StepError(Exception):
    """A sample a policy refused: nothing of it was kept, and ``skip()`` answers in its place.

    Attributes:
        sample: the refused sample's index in the trial (the next sample the policy would keep).
        part: what was wrong: a field (``arm2_pose[5]``), a view (``view 'p1_left'``) or a graph.
    """

    def __init__(self, message: str, sample: int, part: str) -> None:
        super().__init__(message)
        self.sample = sample
        self.part = part


class RefusedSample(StepError, DatasetError):
    """A sample's measurement or frames refused: a value that is not finite, missing, misshapen or implausible."""


class NonFiniteOutput(StepError, CheckpointError):
    """A model's graph answered a value that is not finite from inputs that were."""


def refuse(sample: int, part: str, what: str) -> RefusedSample:
    """The error for ``part`` of ``sample``: ``sample 40: Measurement.arm2_pose[5] (y (mm)) is nan; ...``."""
    return RefusedSample(f"sample {sample}: {part} {what}; {GO_ON}", sample, part)


def checked_output(source: str, sample: int, **outputs: np.ndarray | None) -> None:
    """Raise :class:`NonFiniteOutput` naming ``source`` (a graph) where one of its ``outputs`` is not finite."""
    for name, value in outputs.items():
        if value is not None and not math.isfinite(value.sum()):  # NaN and inf propagate through the sum
            bad = np.argwhere(~np.isfinite(value))
            raise NonFiniteOutput(
                f"sample {sample}: {source} answered {value[tuple(bad[0])]} in {name!r} at {bad[0].tolist()} "
                f"({len(bad)} of {value.size} values not finite) from finite inputs; {GO_ON}",
                sample,
                source,
            )


def _field(measured: Any, name: str, size: int, sample: int) -> np.ndarray:
    raw = getattr(measured, name)
    try:
        value = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise refuse(sample, f"Measurement.{name}", f"is not {size} numbers: {raw!r:.60}") from None
    if value.shape != (size,):
        raise refuse(sample, f"Measurement.{name}", f"must hold {size} values, got shape {value.shape}")
    return value


def checked_measurement(
    measured: Any, sample: int, previous: Mapping[str, np.ndarray] | None, max_step_mm: float = MAX_STEP_MM
) -> dict[str, np.ndarray]:
    """A :class:`~dlfd_lightning.apps.deploy.stream.Measurement`'s fields as (k,) float64 arrays, once checked.

    Args:
        measured: the sample's measurement.
        sample: its index in the trial.
        previous: the last kept sample's ``arm2_pose`` and ``arm1_pose``; None at a trial's first sample, where
            ``last_command`` may be None (it is then left out of the result: nothing was sent yet).
        max_step_mm: the :data:`MAX_STEP_MM` of the check.

    Raises:
        RefusedSample: For a field that is missing, misshapen or not finite, a quaternion that is not a unit one,
            or a position that jumps (see :data:`MAX_STEP_MM`).
    """
    values: dict[str, np.ndarray] = {}
    for name, size in FIELDS:
        if getattr(measured, name) is None:
            if name != "last_command":
                raise refuse(sample, f"Measurement.{name}", "is None")
            if previous is not None:
                raise refuse(
                    sample,
                    "Measurement.last_command",
                    "is None after a trial's first sample: give f[t-1], the command sent at the previous sample "
                    "(or call reset() first where a new trial starts here)",
                )
            continue
        values[name] = _field(measured, name, size, sample)
    if not np.isfinite(np.concatenate(list(values.values()))).all():
        for name, value in values.items():
            bad = np.flatnonzero(~np.isfinite(value))
            if len(bad):
                part = f" ({POSE_PARTS[bad[0]]})" if len(value) == 7 else ""
                raise refuse(sample, f"Measurement.{name}[{bad[0]}]{part}", f"is {value[bad[0]]}")
    _check_plausible(values, sample, previous, max_step_mm)
    return values


def _check_plausible(
    values: Mapping[str, np.ndarray], sample: int, previous: Mapping[str, np.ndarray] | None, max_step_mm: float
) -> None:
    for name in ("arm2_pose", "arm1_pose", "last_command"):
        if name in values:
            norm = float(np.sqrt(values[name][:4] @ values[name][:4]))
            if abs(norm - 1.0) > UNIT_TOLERANCE:
                raise refuse(sample, f"Measurement.{name}[:4]", f"is no unit quaternion (norm {norm:.4g})")
    if previous is None:
        return
    position = values["arm2_pose"][4:]
    since = "since the last kept sample"
    moves = [
        ("Measurement.arm2_pose[4:]", position - previous["arm2_pose"][4:], since),
        ("Measurement.arm1_pose[4:]", values["arm1_pose"][4:] - previous["arm1_pose"][4:], since),
        ("Measurement.last_command[4:]", values["last_command"][4:] - position, "from Arm 2's measured position"),
    ]
    for part, move, where in moves:
        distance = float(np.sqrt(move @ move))
        if distance > max_step_mm:
            raise refuse(
                sample,
                part,
                f"lies {distance:.3g} mm {where} (at most {max_step_mm:g} mm a sample; call reset() first where "
                "a new trial starts here)",
            )


def checked_frame(frame: Any, view: str, sample: int, shape: tuple[int, ...]) -> np.ndarray:
    """One view's frame as a uint8 array, once checked: present, not empty, uint8, a BGR image or ``shape``.

    Raises:
        RefusedSample: For a frame that is None (dropped by the camera), empty, of another type or shape.
    """
    part = f"frame of view {view!r}"
    if frame is None:
        raise refuse(sample, part, "is missing (None): the camera gave no frame")
    array = np.asarray(frame)
    if array.size == 0:
        raise refuse(sample, part, f"is empty (shape {array.shape})")
    if array.dtype != np.uint8:
        raise refuse(sample, part, f"must be uint8, got {array.dtype}")
    if array.shape != shape and (array.ndim != 3 or array.shape[2] != 3):
        raise refuse(sample, part, f"must be a (H0, W0, 3) BGR image or a {shape} frame, got {array.shape}")
    return array
