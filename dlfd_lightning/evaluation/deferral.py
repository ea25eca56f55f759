"""Deferring to the baseline where the model is unsure: a correction shrunk toward ``last_command``.

A model that corrects a baseline predicts ``reference + c`` (``c`` its correction). On a trial unlike the
training trials that correction can be wrong in a steady direction, and the forecast becomes worse than the
rule it replaces. :class:`Deferral` keeps a share of the correction per horizon step ``h``::

    w_h = trust_h * |c|^2 / (|c|^2 + kappa_h * |s|^2)          pose = reference + w_h * c

with ``|c|`` the norm of the position correction and ``|s|`` that of the band's std (the ensemble members'
spread, calibrated): ``trust`` shrinks every correction alike, ``kappa`` shrinks most where the members
disagree about a small correction. ``trust = 0`` (or ``kappa = inf``) is the baseline exactly, ``trust = 1,
kappa = 0`` the model unchanged. :func:`choose_deferral` picks both per step on trials the outer fold did not
hold (a cross-validation fold's validation trials): the smallest pooled error among the settings that keep
every one of those trials within ``worst_limit`` of the baseline, else the setting with the best worst trial.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from typing import Final

import numpy as np

from dlfd_lightning.core.constants import POS_SLICE, QUAT_SLICE
from dlfd_lightning.evaluation.out_of_fold import Predictions, trial_sums

TRUST_GRID: Final = tuple(round(0.1 * k, 1) for k in range(11))
"""The shares of the correction :func:`choose_deferral` tries: 0, 0.1, ..., 1."""
KAPPA_GRID: Final = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
"""The band weights it tries (a model without a band: 0 alone)."""


@dataclasses.dataclass(frozen=True)
class Deferral:
    """How much of a model's correction to its baseline to keep, per horizon step.

    Attributes:
        trust: (H,) the share kept of every correction, in [0, 1].
        kappa: (H,) the weight of the band against the correction (0: the band plays no part; inf: defer).
    """

    trust: tuple[float, ...]
    kappa: tuple[float, ...]

    @classmethod
    def identity(cls, horizon: int) -> Deferral:
        """The model unchanged."""
        return cls((1.0,) * horizon, (0.0,) * horizon)

    def weights(self, model: np.ndarray, reference: np.ndarray, std: np.ndarray | None) -> np.ndarray:
        """(N, H, 7) x 2 and the (N, H, 7) std (or None) -> (N, H) the share of each correction kept."""
        correction = np.sum((model[..., POS_SLICE] - reference[..., POS_SLICE]) ** 2, axis=-1)  # (N, H) |c|^2
        trust = np.asarray(self.trust, dtype=float)  # (H,)
        kappa = np.asarray(self.kappa, dtype=float)  # (H,)
        if std is None or not np.any(kappa):
            return np.broadcast_to(trust, correction.shape).copy()
        spread = np.sum(std[..., POS_SLICE] ** 2, axis=-1)  # (N, H) |s|^2
        with np.errstate(invalid="ignore", divide="ignore"):
            share = correction / (correction + kappa * spread)
        # no correction, or no spread and no weight: nothing to shrink; an infinite weight defers entirely
        share = np.where(correction + kappa * spread > 0, share, 1.0)
        share = np.where(np.isinf(kappa), 0.0, np.nan_to_num(share, nan=1.0))
        return trust * share

    def apply(self, model: np.ndarray, reference: np.ndarray, std: np.ndarray | None) -> np.ndarray:
        """(N, H, 7) the model's poses with each correction shrunk toward ``reference``'s (unit quaternions).

        Where a step's share is 0 the pose is ``reference``'s exactly.
        """
        return shrink_toward(model, reference, self.weights(model, reference, std))


def shrink_toward(model: np.ndarray, reference: np.ndarray, share: np.ndarray) -> np.ndarray:
    """(N, H, 7) x 2 poses and (N, H) shares in [0, 1] -> ``reference + share * (model - reference)``, per pose.

    The quaternions are blended from the reference's side (q and -q are one rotation) and renormalised; where
    the share is 0 the pose is ``reference``'s exactly.
    """
    # a controller runs this at every sample on one window: the rare cases (a flipped quaternion, a zero norm, a
    # share of 0) take their numpy calls only when they occur
    w = share[..., None]  # (N, H, 1)
    flip = (model[..., QUAT_SLICE] * reference[..., QUAT_SLICE]).sum(-1) < 0  # (N, H)
    aligned = model
    if flip.any():
        aligned = model.copy()
        aligned[flip, QUAT_SLICE] *= -1.0
    pose = reference + w * (aligned - reference)
    blended = pose[..., QUAT_SLICE]
    norm = np.sqrt((blended * blended).sum(-1, keepdims=True))  # np.linalg.norm's own sum, at a third of its cost
    blended /= norm if norm.all() else np.where(norm > 0, norm, 1.0)
    return pose if share.all() else np.where(w == 0, reference, pose)


def choose_per_step(pooled: np.ndarray, worst: np.ndarray, worst_limit: float) -> list[int]:
    """(C, H) pooled and worst-trial changes of C candidate settings -> each step's chosen candidate.

    Among the candidates whose worst trial is at most ``worst_limit`` worse than the baseline, the one of the
    smallest pooled change; if none, the one whose worst trial is best. Ties go to the earlier candidate.
    """
    chosen = []
    for h in range(pooled.shape[1]):
        feasible = worst[:, h] <= worst_limit
        chosen.append(
            int(np.argmin(np.where(feasible, pooled[:, h], np.inf))) if feasible.any() else int(np.argmin(worst[:, h]))
        )
    return chosen


def candidate_changes(pred: Predictions, poses: Iterable[np.ndarray], reference: str) -> tuple[np.ndarray, np.ndarray]:
    """The (C, H) pooled and worst-trial changes against ``reference`` of C candidate poses on ``pred``'s windows.

    ``poses`` may be a generator: one candidate's (N, H, 7) poses are held at a time.
    """
    _, ref_sums, _ = trial_sums(pred, reference)  # (T, H)
    pooled, worst = [], []
    for pose in poses:
        _, sums, _ = trial_sums(pred.with_pose("candidate", pose), "candidate")
        pooled.append(sums.sum(0) / ref_sums.sum(0) - 1.0)
        worst.append((sums / np.maximum(ref_sums, 1e-300) - 1.0).max(0))
    return np.stack(pooled), np.stack(worst)


def choose_deferral(
    pred: Predictions,
    reference: str = "last_command",
    worst_limit: float = 0.05,
    trusts: Sequence[float] = TRUST_GRID,
    kappas: Sequence[float] = KAPPA_GRID,
) -> Deferral:
    """The deferral of ``pred.poses["model"]`` toward ``reference`` chosen on ``pred``'s trials, per step.

    Per step: among the (trust, kappa) settings whose every trial is at most ``worst_limit`` (a fraction)
    worse than ``reference``, the one of the smallest pooled mean position error; if none keeps every trial
    there, the one whose worst trial is best. Ties go to the earlier setting of the grids (less kept).

    Args:
        pred: Predictions of trials the outer fold did not hold, with ``model`` and ``reference`` poses.
        reference: The baseline the model corrects.
        worst_limit: How much worse than the baseline a trial may be.
        trusts: The shares tried.
        kappas: The band weights tried (0 alone when ``pred`` has no band).
    """
    horizon = pred.mask.shape[1]
    candidates = [(tr, ka) for tr in trusts for ka in (kappas if pred.std is not None else (0.0,))]
    poses = (
        Deferral((tr,) * horizon, (ka,) * horizon).apply(pred.poses["model"], pred.poses[reference], pred.std)
        for tr, ka in candidates
    )
    chosen = choose_per_step(*candidate_changes(pred, poses, reference), worst_limit)
    return Deferral(tuple(float(candidates[i][0]) for i in chosen), tuple(float(candidates[i][1]) for i in chosen))
