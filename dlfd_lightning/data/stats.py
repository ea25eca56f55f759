"""Normalisation statistics, fitted on training trials only.

:func:`fit_stats` reads the training sequences; the model's
``Normalizer`` (a model part) keeps the result as buffers, so the statistics travel
inside every checkpoint and a loaded model normalises exactly as it did in training.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dlfd_lightning.data.windows import TrialSequence

STAT_NAMES = ("state", "delta", "pose", "calibration")


def fit_stats(sequences: Sequence[TrialSequence], calibration: np.ndarray) -> dict[str, np.ndarray]:
    """Mean and standard deviation of state, target delta, label pose and calibration.

    Args:
        sequences: the TRAINING trials only.
        calibration: (V, C) calibration of the training views.

    Returns:
        ``{name}_mean`` and ``{name}_std`` float64 arrays for each name of :data:`STAT_NAMES`.
    """
    if not sequences:
        raise ValueError("cannot fit normalisation statistics on an empty set of training trials")
    state = np.concatenate([s.state for s in sequences])  # (S, D)
    delta = np.concatenate([s.next_pose - s.current_pose for s in sequences])  # (S, 7)
    pose = np.concatenate([s.next_pose for s in sequences])  # (S, 7) z-units of the paper: fitted on labels
    stats: dict[str, np.ndarray] = {}
    for name, values in (("state", state), ("delta", delta), ("pose", pose), ("calibration", calibration)):
        stats[f"{name}_mean"] = values.mean(axis=0)
        stats[f"{name}_std"] = values.std(axis=0)
    return stats
