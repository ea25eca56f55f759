"""The band kept honest on the trial at hand: its width re-scaled online by its own misses (adaptive conformal).

The band's scale is calibrated on the validation trials (:mod:`~dlfd_lightning.evaluation.bands`), so a trial
faster or steadier than those is covered less or more than 95%. Within a trial, each label tells soon after
the forecast whether it fell inside (the causality of :mod:`~dlfd_lightning.evaluation.online_gate`: the label
of window ``t'`` at step ``h`` is known from sample ``t' + h`` on). Per step, :class:`OnlineBand` multiplies
the band's std by ``m``, updated with every known label as adaptive conformal inference does::

    log m  <-  log m + rate * (missed - 0.05)          missed: the share of the label's 3 positions outside

so a trial whose band misses more than 5% widens it, one that misses less narrows it; ``m`` starts at 1 with
each trial and stays within [1/4, 4]. A label is scored against the band as it is now (``m`` times the
forecast's own std), not as it was sent: at step h the labels arrive h samples late, and scoring each against
its older, narrower band would widen the band once for every forecast still in flight. ``rate`` (0: the
calibrated band unchanged) is chosen per step on trials the outer fold did not hold (:func:`choose_band`).
numpy alone; :class:`~dlfd_lightning.evaluation.online_record.OnlineRecord` is the same one sample at a time.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Final

import numpy as np

from dlfd_lightning.core.constants import POS_SLICE, Z95
from dlfd_lightning.evaluation.out_of_fold import Predictions

MISS_RATE: Final = 0.05
"""The share of labels a 95% band may miss."""
RATE_GRID: Final = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2)
"""The step sizes :func:`choose_band` tries (per known label, on log m)."""
LOG_LIMIT: Final = float(np.log(4.0))
"""``|log m|`` stays below this: the band is at most 4 times narrower or wider than calibrated."""


def missed(pose: np.ndarray, std: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(..., 7) x 3 -> (...) the share of the 3 positions outside ``pose +- Z95 * std``."""
    outside = np.abs(pose[..., POS_SLICE] - true[..., POS_SLICE]) > Z95 * std[..., POS_SLICE]
    return outside.mean(-1)


@dataclasses.dataclass(frozen=True)
class OnlineBand:
    """Per horizon step, how fast a trial's misses re-scale its band.

    Attributes:
        rate: (H,) the step size on the log of the band's multiplier, >= 0 (0: unchanged).
    """

    rate: tuple[float, ...]

    def multipliers(self, pred: Predictions, model: str = "model") -> np.ndarray:
        """(N, H) each window's multiplier of the std, from the labels known at its sample (``pred.std`` set).

        The band of window t surrounds ``model``'s poses with ``pred.std`` times the multiplier; each known label
        is scored against its forecast's std times the multiplier of the moment.
        """
        if pred.std is None:
            raise ValueError("OnlineBand needs the model's std (a model with a band)")
        rate = np.asarray(self.rate, dtype=float)  # (H,)
        horizon = len(rate)
        scale = np.ones(pred.mask.shape)
        for trial in np.unique(pred.trial):
            rows = np.flatnonzero(pred.trial == trial)
            rows = rows[np.argsort(pred.t[rows], kind="stable")]  # the trial's windows in time order
            times = pred.t[rows]
            log_m = np.zeros(horizon)  # (H,)
            counted = np.zeros(horizon, dtype=np.int64)  # (H,) the first windows whose labels are in, per step
            for i, t in enumerate(times):
                for h in range(horizon):
                    # the step-(h + 1) label f[t' + h] of window t' is known at t once t' + h + 1 <= t
                    known = int(np.searchsorted(times, t - h - 1, side="right"))
                    for j in range(counted[h], known):
                        if pred.mask[rows[j], h]:
                            now = pred.std[rows[j], h] * np.exp(log_m[h])  # that forecast's band, as it is now
                            miss = missed(pred.poses[model][rows[j], h], now, pred.true[rows[j], h])
                            log_m[h] = np.clip(log_m[h] + rate[h] * (miss - MISS_RATE), -LOG_LIMIT, LOG_LIMIT)
                    counted[h] = max(counted[h], known)
                scale[rows[i]] = np.exp(log_m)
        return scale


def choose_band(pred: Predictions, model: str = "model", rates: Sequence[float] = RATE_GRID) -> OnlineBand:
    """The band's rate per step chosen on ``pred``'s trials: the trials' coverage closest to 95%.

    Per step: the rate whose trials' coverages lie nearest 95% (the mean absolute gap over trials), ties to
    the smaller rate.
    """
    horizon = pred.mask.shape[1]
    if pred.std is None:
        raise ValueError("choose_band needs the model's std (a model with a band)")
    trials = np.unique(pred.trial)
    index = np.searchsorted(trials, pred.trial)
    gaps = []
    for rate in rates:
        scale = OnlineBand((rate,) * horizon).multipliers(pred, model)  # (N, H)
        inside = 1.0 - missed(pred.poses[model], pred.std * scale[..., None], pred.true)  # (N, H)
        covered, counted = np.zeros((len(trials), horizon)), np.zeros((len(trials), horizon))
        np.add.at(covered, index, np.where(pred.mask, inside, 0.0))
        np.add.at(counted, index, pred.mask.astype(float))
        coverage = covered / np.maximum(counted, 1.0)  # (T, H)
        gaps.append(np.abs(coverage - (1.0 - MISS_RATE)).mean(0))  # (H,)
    chosen = np.argmin(np.stack(gaps), axis=0)  # (H,) the first of the smallest: the smaller rate
    return OnlineBand(tuple(float(rates[i]) for i in chosen))
