"""Adapting the model to the trial at hand: its correction re-weighted online from the trial's own record.

A model that corrects a baseline predicts ``r + c`` (``r`` the baseline's pose, ``c`` its correction). On a
trial unlike the training trials the correction is too large, too small, or off by a steady amount. Within a
trial the controller learns each forecast's label soon after making it: the label of window ``t'`` at horizon
step ``h`` is the command ``f[t' + h - 1]``, sent (and known) from sample ``t' + h`` on, the causality of
:mod:`~dlfd_lightning.evaluation.online_gate`. Per step, :class:`OnlineAdaptation` fits the position of those
labels ``y`` as::

    y - r  =  w * c  (+ b)                  pose = r + w * c (+ b)

``w`` a weight on the correction (1: the model as trained), ``b`` (with ``offset``) a steady 3-D offset,
``theta = (w, b)``. The estimate is the Kalman filter of ``theta`` under this linear measurement (the extended
Kalman filter's update where the measurement is linear in the weights), with exponential forgetting
(recursive least squares): with ``A = sum lam^age Phi^T Phi``, ``v = sum lam^age Phi^T y`` and ``n = sum
lam^age`` over the known windows::

    theta = (A + L0)^-1 (v + L0 theta0),    theta0 = (1, 0, 0, 0),    L0 = prior * diag(A) / n

``forgetting`` (``lam``) sets how fast the trial's older windows fade (1: never); ``prior`` is the prior's
weight in windows, relative to the record's own mean energy per window, so it never fades and is free of the
step's scale: with nothing known the model is unchanged. ``w`` is kept in [0, 2]. The state starts afresh
with each trial. :func:`choose_adaptation` picks both settings per step on trials the outer fold did not hold,
by :func:`~dlfd_lightning.evaluation.deferral.choose_per_step`'s rule.

The same estimate one sample at a time, for a controller, is
:class:`~dlfd_lightning.evaluation.online_record.OnlineRecord`'s (numpy alone).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Final

import numpy as np

from dlfd_lightning.core.constants import POS_SLICE
from dlfd_lightning.evaluation.deferral import candidate_changes, choose_per_step, shrink_toward
from dlfd_lightning.evaluation.out_of_fold import Predictions

FORGETTING_GRID: Final = (0.9, 0.95, 0.98, 0.99, 1.0)
"""The forgetting factors :func:`choose_adaptation` tries, per known window (0.98: about 50 windows, 2 s)."""
PRIOR_GRID: Final = (5.0, 25.0, 100.0, 400.0)
"""The prior's weights it tries, in windows of the trial's own record."""
WEIGHT_RANGE: Final = (0.0, 2.0)
"""The weight on the correction is kept here: never against the model's direction, at most twice it."""


def _features(correction: np.ndarray, offset: bool) -> np.ndarray:
    """(..., 3) position corrections -> (..., 3, P) each window's design matrix ``Phi``: ``[c]`` or ``[c, I]``."""
    if not offset:
        return correction[..., None]
    eye = np.broadcast_to(np.eye(3), (*correction.shape[:-1], 3, 3))
    return np.concatenate([correction[..., None], eye], axis=-1)


def _statistics(correction: np.ndarray, target: np.ndarray, offset: bool) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) corrections and targets ``y - r`` -> (..., P, P) ``Phi^T Phi`` and (..., P) ``Phi^T y``."""
    phi = _features(correction, offset)  # (..., 3, P)
    return np.einsum("...ip,...iq->...pq", phi, phi), np.einsum("...ip,...i->...p", phi, target)


def _solve(gram: np.ndarray, moment: np.ndarray, count: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """(..., P, P), (..., P), (...) and the prior's weight (...) -> (..., P) ``theta``; ``theta0`` where n = 0."""
    size = gram.shape[-1]
    theta0 = np.zeros(size)
    theta0[0] = 1.0
    diagonal = np.diagonal(gram, axis1=-2, axis2=-1)  # (..., P)
    with np.errstate(invalid="ignore", divide="ignore"):
        energy = np.where(count[..., None] > 0, diagonal / count[..., None], 0.0)
    precision = np.asarray(prior)[..., None] * np.maximum(energy, 1e-12)  # (..., P) L0's diagonal
    theta = np.linalg.solve(gram + precision[..., None] * np.eye(size), (moment + precision * theta0)[..., None])
    theta = theta[..., 0]
    theta[..., 0] = np.clip(theta[..., 0], *WEIGHT_RANGE)
    return np.where(count[..., None] > 0, theta, theta0)


def adapted_pose(model: np.ndarray, reference: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(..., 7) x 2 poses and (..., P) ``theta`` -> ``r + w * c (+ b)``: the quaternion blended by ``w`` as well."""
    pose = shrink_toward(model[None], reference[None], theta[None, ..., 0])[0]
    if theta.shape[-1] > 1:
        pose[..., POS_SLICE] = pose[..., POS_SLICE] + theta[..., 1:]
    return pose


@dataclasses.dataclass(frozen=True)
class OnlineAdaptation:
    """Per horizon step, how the trial's record re-weights (and, with ``offset``, shifts) the model's correction.

    Attributes:
        forgetting: (H,) the factor each known window's weight is multiplied by as the next one arrives, (0, 1].
        prior: (H,) the prior's weight toward the model as trained, in windows, > 0.
        offset: Also fit a steady 3-D offset of the position per step.
    """

    forgetting: tuple[float, ...]
    prior: tuple[float, ...]
    offset: bool = False

    def theta(self, pred: Predictions, model: str = "model", reference: str = "last_command") -> np.ndarray:
        """(N, H, P) each window's ``(w, b)`` from the labels known at its sample (its own and later never enter).

        Needs every window of a trial that is to count (``pred`` as a fold predicted it: any order).
        """
        from scipy.signal import lfilter  # the offline side alone: a controller's OnlineRecord needs numpy

        correction = pred.poses[model][..., POS_SLICE] - pred.poses[reference][..., POS_SLICE]  # (N, H, 3)
        target = pred.true[..., POS_SLICE] - pred.poses[reference][..., POS_SLICE]
        gram, moment = _statistics(correction, target, self.offset)  # (N, H, P, P), (N, H, P)
        known_label = pred.mask.astype(float)  # (N, H): a label past the trial's end never arrives
        gram, moment = gram * known_label[..., None, None], moment * known_label[..., None]
        size = gram.shape[-1]
        flat = np.concatenate([gram.reshape(*gram.shape[:2], -1), moment, known_label[..., None]], -1)  # (N, H, S)
        forgetting = np.asarray(self.forgetting, dtype=float)
        theta = np.empty((*pred.mask.shape, size))
        for trial in np.unique(pred.trial):
            rows = np.flatnonzero(pred.trial == trial)
            rows = rows[np.argsort(pred.t[rows], kind="stable")]  # (W,) the trial's windows in time order
            t = pred.t[rows]
            summed = np.empty((len(rows), *flat.shape[1:]))  # (W, H, S) forgetting-weighted sums up to each window
            for lam in np.unique(forgetting):
                steps = forgetting == lam
                summed[:, steps] = lfilter([1.0], [1.0, -lam], flat[rows][:, steps], axis=0)
            for h in range(flat.shape[1]):
                # windows whose step-(h + 1) label f[t' + h] is known at t: t' + h + 1 <= t
                known = np.searchsorted(t, t - h - 1, side="right")  # (W,)
                record = np.where((known > 0)[:, None], summed[np.maximum(known - 1, 0), h], 0.0)  # (W, S)
                theta[rows, h] = _solve(
                    record[:, : size * size].reshape(-1, size, size),
                    record[:, size * size : -1],
                    record[:, -1],
                    np.full(len(rows), self.prior[h]),
                )
        return theta

    def apply(self, pred: Predictions, model: str = "model", reference: str = "last_command") -> np.ndarray:
        """(N, H, 7) ``model``'s poses adapted to each trial's record so far."""
        return adapted_pose(pred.poses[model], pred.poses[reference], self.theta(pred, model, reference))


def choose_adaptation(
    pred: Predictions,
    model: str = "model",
    reference: str = "last_command",
    worst_limit: float = 0.05,
    offset: bool = False,
    forgettings: Sequence[float] = FORGETTING_GRID,
    priors: Sequence[float] = PRIOR_GRID,
) -> OnlineAdaptation:
    """The adaptation of ``pred.poses[model]`` chosen on ``pred``'s trials, per step.

    Per step: among the (forgetting, prior) settings whose every trial is at most ``worst_limit`` worse than
    ``reference``, the one of the smallest pooled error; else the one whose worst trial is best.
    """
    horizon = pred.mask.shape[1]
    candidates = [(lam, prior) for lam in forgettings for prior in priors]
    poses = (
        OnlineAdaptation((lam,) * horizon, (prior,) * horizon, offset).apply(pred, model, reference)
        for lam, prior in candidates
    )
    chosen = choose_per_step(*candidate_changes(pred, poses, reference), worst_limit)
    return OnlineAdaptation(
        tuple(float(candidates[i][0]) for i in chosen), tuple(float(candidates[i][1]) for i in chosen), offset
    )
