"""Deferring to the baseline on a trial where the model has been doing worse: a gate on the trial's own record.

A fixed deferral (:mod:`~dlfd_lightning.evaluation.deferral`) shrinks every trial's correction alike, so a
trial unlike the training trials stays worse than the rule the model replaces. Within a trial, though, the
controller learns how good each forecast was soon after making it: the label of the window at ``t'`` for
horizon step ``h`` is the command ``f[t' + h - 1]``, sent (and known) from sample ``t' + h`` on. At sample
``t`` the gate compares the model's summed position error with the baseline's over the trial's windows whose
step-``h`` label is already known (``t' + h <= t``, the last command ``f[t - 1]`` included, nothing later)
and keeps the share of the correction::

    w = clip(1 - (ratio - 1) / width, 0, 1),      ratio = sum(model error) / sum(baseline error)

so the model is kept while it has done at least as well as the baseline, and dropped as its record falls
behind (``width = 0``: a switch at ratio 1). Until ``warmup`` windows are known the model is kept. The state
starts afresh with each trial. :func:`choose_gate` picks ``width`` and ``warmup`` per step on trials the outer
fold did not hold, by :func:`~dlfd_lightning.evaluation.deferral.choose_per_step`'s rule. The same shares one
sample at a time, for a controller, are :class:`~dlfd_lightning.evaluation.online_record.OnlineRecord`'s.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Final

import numpy as np

from dlfd_lightning.evaluation.deferral import candidate_changes, choose_per_step, shrink_toward
from dlfd_lightning.evaluation.out_of_fold import Predictions, position_errors

WIDTH_GRID: Final = (0.0, 0.1, 0.2, 0.4)
"""The ratio spans over which :func:`choose_gate` lets the share fall from 1 to 0."""
WARMUP_GRID: Final = (0, 25, 50)
"""The known windows :func:`choose_gate` tries before the gate may act (25 samples: 1 s)."""


@dataclasses.dataclass(frozen=True)
class OnlineGate:
    """Per horizon step, how a trial's record so far sets the share of the model's correction kept.

    Attributes:
        width: (H,) the ratio span over which the share falls from 1 (ratio 1) to 0 (ratio 1 + width), >= 0.
        warmup: (H,) the known windows before the gate may act, >= 0.
    """

    width: tuple[float, ...]
    warmup: tuple[int, ...]

    def weights(self, pred: Predictions, model: str = "model", reference: str = "last_command") -> np.ndarray:
        """(N, H) the share of ``model``'s correction kept in each window, from what was known at its sample.

        Needs every window of a trial that is to count (``pred`` as a fold predicted it: each trial's windows,
        any order); a window's own labels and later ones never enter its share.
        """
        own = np.where(pred.mask, position_errors(pred.poses[model], pred.true), 0.0)  # (N, H) mm
        base = np.where(pred.mask, position_errors(pred.poses[reference], pred.true), 0.0)  # (N, H)
        width, warmup = np.asarray(self.width, dtype=float), np.asarray(self.warmup)  # (H,) each
        share = np.ones(own.shape)
        for trial in np.unique(pred.trial):
            rows = np.flatnonzero(pred.trial == trial)
            rows = rows[np.argsort(pred.t[rows], kind="stable")]  # (W,) the trial's windows in time order
            t = pred.t[rows]  # (W,)
            past_own = np.cumsum(own[rows], axis=0)  # (W, H): summed over the first k + 1 windows
            past_base = np.cumsum(base[rows], axis=0)
            past_count = np.cumsum(pred.mask[rows], axis=0)
            for h in range(own.shape[1]):
                # windows whose step-(h + 1) label f[t' + h] is known at t: t' + h + 1 <= t
                known = np.searchsorted(t, t - h - 1, side="right")  # (W,) how many of the first windows
                last = np.maximum(known - 1, 0)
                sum_own = np.where(known > 0, past_own[last, h], 0.0)
                sum_base = np.where(known > 0, past_base[last, h], 0.0)
                count = np.where(known > 0, past_count[last, h], 0)
                share[rows, h] = kept_share(sum_own, sum_base, count, width[h], warmup[h])
        return share

    def apply(self, pred: Predictions, model: str = "model", reference: str = "last_command") -> np.ndarray:
        """(N, H, 7) ``model``'s poses gated toward ``reference``'s: exactly ``reference``'s where the share is 0."""
        return shrink_toward(pred.poses[model], pred.poses[reference], self.weights(pred, model, reference))


def kept_share(
    sum_own: np.ndarray, sum_base: np.ndarray, count: np.ndarray, width: np.ndarray | float, warmup: np.ndarray | int
) -> np.ndarray:
    """The share of the correction kept from a record: summed errors of the model and the baseline, known count.

    ``1`` until ``warmup`` windows are known or while the model's sum is at most the baseline's, falling
    linearly to 0 at ``1 + width`` times it (a switch for ``width = 0``). Shapes broadcast.
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(sum_base > 0, sum_own / sum_base, 0.0)
        falling = np.minimum(np.maximum(1.0 - (ratio - 1.0) / width, 0.0), 1.0)  # np.clip's, without its wrapper
    kept = np.where(np.asarray(width) > 0, falling, ratio <= 1.0)
    return np.where(count < warmup, 1.0, kept)


def choose_gate(
    pred: Predictions,
    model: str = "model",
    reference: str = "last_command",
    worst_limit: float = 0.05,
    widths: Sequence[float] = WIDTH_GRID,
    warmups: Sequence[int] = WARMUP_GRID,
) -> OnlineGate:
    """The gate of ``pred.poses[model]`` toward ``reference`` chosen on ``pred``'s trials, per step.

    Per step: among the (width, warmup) settings whose every trial is at most ``worst_limit`` worse than
    ``reference``, the one of the smallest pooled error; else the one whose worst trial is best.
    """
    horizon = pred.mask.shape[1]
    candidates = [(width, warmup) for width in widths for warmup in warmups]
    poses = (OnlineGate((wd,) * horizon, (wu,) * horizon).apply(pred, model, reference) for wd, wu in candidates)
    chosen = choose_per_step(*candidate_changes(pred, poses, reference), worst_limit)
    return OnlineGate(tuple(float(candidates[i][0]) for i in chosen), tuple(int(candidates[i][1]) for i in chosen))
