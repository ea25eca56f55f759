"""Bootstrap resampling of the training windows for bagging ensembles (the paper's bagged CNN and GRU).

Member ``k`` (1-based) of an ensemble trains on a bootstrap resample drawn with seed ``seed + k - 1``: by
trial (the default: the windows of one trial are strongly correlated, so resampling windows would give every
member nearly every trial and little diversity), or by window. An optional extra member, the paper's, trains
on all training windows once each.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

BOOTSTRAPS = ("trial", "window")
"""What a bootstrap resample draws with replacement: whole training trials, or single windows."""


def bootstrap_trials(trials: Sequence[int], seed: int) -> list[int]:
    """As many trials as given, drawn from them with replacement (sorted; a trial drawn twice appears twice)."""
    if not trials:
        raise ValueError("cannot draw a bootstrap resample from no trials")
    rng = np.random.default_rng(seed)
    return sorted(int(t) for t in rng.choice(np.asarray(trials), size=len(trials), replace=True))


def member_windows(window_trials: np.ndarray, bootstrap: str | None, seed: int) -> np.ndarray:
    """Indices into the training windows that one member trains on (with repeats).

    Args:
        window_trials: (W,) the trial number of each training window.
        bootstrap: ``trial`` (every window of each drawn trial, once per draw), ``window`` (W windows
            drawn with replacement), or None (every window once: the member trained on all data).
        seed: the resample's seed.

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
        return np.concatenate([by_trial[t] for t in bootstrap_trials(trials, seed)]).astype(np.int64)
    raise ValueError(f"bootstrap must be one of {list(BOOTSTRAPS)} or None, got {bootstrap!r}")
