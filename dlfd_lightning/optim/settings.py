"""The extended Kalman filter's settings: one frozen record, checked once, and the annealing of ``q`` and ``r``."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Literal, get_args

EKFMode = Literal["global", "group", "layer", "neuron"]
"""Block structure of ``P`` (see :mod:`dlfd_lightning.optim.ekf`)."""


@dataclass(frozen=True)
class EKFSettings:
    """The seven settings of an :class:`~dlfd_lightning.optim.ekf.ExtendedKalmanFilter`, checked on creation.

    The one place they are documented: :class:`~dlfd_lightning.tasks.kf_rmlp.KFRMLPTask` takes them as its
    ``filter`` group (its defaults, ``tasks.settings.KF_FILTER``, suit targets of unit variance). One
    innovation covariance couples every parameter group, so they are filter-wide: a group cannot override them.

    Attributes:
        p0: Initial covariance ``P0 = p0 I`` (literature: around 100 for weights of order one).
        r: Measurement noise variance ``R = r I`` at step 0, in the targets' units squared.
        r_min: Floor that ``r`` decays to exponentially over ``anneal_steps`` updates (``r_min == r`` keeps it
            fixed); also the noise term of the confidence band once annealed.
        q: Process noise variance ``Q = q I`` at step 0; it keeps ``P`` from collapsing and lets the filter
            keep learning.
        q_min: Floor that ``q`` decays to exponentially over ``anneal_steps`` updates (``q_min == q`` keeps it
            fixed).
        anneal_steps: Number of applied updates over which ``q`` and ``r`` go from start to floor (about a
            run's number of batches); 0 uses the floors from the first step.
        mode: Block structure of ``P``: ``"global"`` (full EKF), ``"group"`` (one block per parameter group),
            ``"layer"`` (one per tensor) or ``"neuron"`` (node-decoupled: one per neuron).

    Raises:
        ValueError: On a non-positive ``p0`` or ``r``, a negative ``q``, a floor above its start, a zero floor
            with a non-zero start, a negative ``anneal_steps`` or an unknown ``mode``.
    """

    p0: float = 100.0
    r: float = 1.0
    r_min: float = 0.01
    q: float = 1e-2
    q_min: float = 1e-6
    anneal_steps: int = 10_000
    mode: EKFMode = "global"

    def __post_init__(self) -> None:
        if not self.p0 > 0:
            raise ValueError(f"ExtendedKalmanFilter: p0 must be > 0 (P0 = p0 I is a covariance), got {self.p0}")
        for name, start, floor, strict in (("r", self.r, self.r_min, True), ("q", self.q, self.q_min, False)):
            _check_schedule(name, start, floor, strict)
        if self.anneal_steps < 0:
            raise ValueError(f"ExtendedKalmanFilter: anneal_steps must be >= 0, got {self.anneal_steps}")
        if self.mode not in get_args(EKFMode):
            raise ValueError(f"ExtendedKalmanFilter: mode must be one of {get_args(EKFMode)}, got {self.mode!r}")

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The settings' names, in order: the filter-wide keys of every parameter group."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> EKFSettings:
        """The settings named in ``values`` (an old release's flat task hyperparameters, say); others are ignored."""
        return cls(**{name: values[name] for name in cls.names() if name in values})

    def group_defaults(self) -> dict[str, Any]:
        """The settings as an optimizer's defaults: plain floats, an int and a string, as checkpoints hold them."""
        return {
            "p0": float(self.p0),
            "r": float(self.r),
            "r_min": float(self.r_min),
            "q": float(self.q),
            "q_min": float(self.q_min),
            "anneal_steps": int(self.anneal_steps),
            "mode": self.mode,
        }


def _check_schedule(name: str, start: float, floor: float, strict: bool) -> None:
    """Refuse a start or floor of an annealed noise variance that the schedule cannot follow."""
    if not (start > 0 if strict else start >= 0):
        bound = "> 0" if strict else ">= 0"
        raise ValueError(f"ExtendedKalmanFilter: {name} must be {bound}, got {start}")
    if not 0 <= floor <= start:
        raise ValueError(
            f"ExtendedKalmanFilter: {name}_min must lie in [0, {name}={start}] (it is annealed downwards), got {floor}"
        )
    if floor == 0 and start != 0:
        raise ValueError(
            f"ExtendedKalmanFilter: {name}_min=0 cannot be reached by exponential annealing from "
            f"{name}={start}; use a small positive floor such as {start * 1e-4:g}, or {name}_min={start}"
        )


def annealed(start: float, end: float, step: int, steps: int) -> float:
    """Exponential interpolation from ``start`` (step 0) to ``end`` (step ``steps`` and after)."""
    if start == end or step >= steps:
        return end
    return start * math.pow(end / start, step / steps)
