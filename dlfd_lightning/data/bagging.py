"""Bootstrap resampling of the training windows for bagging ensembles (the paper's bagged CNN and GRU).

Member ``k`` (1-based) of an ensemble trains on a bootstrap resample drawn with seed ``seed + k - 1``: by
trial (the default: the windows of one trial are strongly correlated, so resampling windows would give every
member nearly every trial and little diversity), or by window. An optional extra member, the paper's, trains
on all training windows once each. With a ``recency`` half-life the trial draw favours the newest trials (the
trial numbers are the order of recording): a trial ``recency`` trials older than the newest is drawn half as
often.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

BOOTSTRAPS = ("trial", "window")
"""What a bootstrap resample draws with replacement: whole training trials, or single windows."""


def bootstrap_trials(trials: Sequence[int], seed: int, recency: float | None = None) -> list[int]:
    """As many trials as given, drawn from them with replacement (sorted; a trial drawn twice appears twice).

    ``recency`` (a half-life in trials; None: every trial alike) weights trial ``t`` by
    ``0.5 ** (rank of the newest - rank of t) / recency``.
    """
    if not trials:
        raise ValueError("cannot draw a bootstrap resample from no trials")
    if recency is not None and recency <= 0:
        raise ValueError(f"recency must be a positive half-life in trials, got {recency}")
    ordered = np.asarray(sorted(trials))
    weights = None
    if recency is not None:
        age = len(ordered) - 1 - np.arange(len(ordered))  # (T,) 0 for the newest
        weights = 0.5 ** (age / recency)
        weights = weights / weights.sum()
    rng = np.random.default_rng(seed)
    return sorted(int(t) for t in rng.choice(ordered, size=len(trials), replace=True, p=weights))


def member_windows(
    window_trials: np.ndarray, bootstrap: str | None, seed: int, recency: float | None = None
) -> np.ndarray:
    """Indices into the training windows that one member trains on (with repeats).

    Args:
        window_trials: (W,) the trial number of each training window.
        bootstrap: ``trial`` (every window of each drawn trial, once per draw), ``window`` (W windows
            drawn with replacement), or None (every window once: the member trained on all data).
        seed: the resample's seed.
        recency: with ``trial``, the half-life in trials of the newest trials' extra weight (None: none).

    Returns:
        (W',) int64 window indices; W' = W for ``window`` and None, about W for ``trial``.

    Raises:
        ValueError: For another ``bootstrap``.
    """
    n = len(window_trials)
    if bootstrap is None:
        return np.arange(n, dtype=np.int64)
    if bootstrap == "window":
        return np.random.default_rng(seed).integers(0, n, size=n, dtype=np.int64)
    if bootstrap == "trial":
        trials = sorted({int(t) for t in window_trials})
        by_trial = {t: np.flatnonzero(window_trials == t) for t in trials}
        return np.concatenate([by_trial[t] for t in bootstrap_trials(trials, seed, recency)]).astype(np.int64)
    raise ValueError(f"bootstrap must be one of {list(BOOTSTRAPS)} or None, got {bootstrap!r}")
