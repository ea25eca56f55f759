"""Normalisation statistics, fitted on training trials only.

:func:`fit_stats` reads the training sequences; the model's
``Normalizer`` (a model part) keeps the result as buffers, so the statistics travel
inside every checkpoint and a loaded model normalises exactly as it did in training.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from dlfd_lightning.core.constants import MIN_STD
from dlfd_lightning.data.state import future_samples, last_commands
from dlfd_lightning.data.windows import TrialSequence
from dlfd_lightning.evaluation.baselines import BASELINES

STAT_NAMES = ("state", "pose", "calibration")
"""Statistics with a mean and a standard deviation; the residual has a spread only (see :func:`fit_stats`)."""


def baseline_residuals(sequence: TrialSequence, reference: str, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """The labels' residual to a baseline at every sample and horizon step of one trial.

    Args:
        sequence: the trial.
        reference: a name of :data:`~dlfd_lightning.evaluation.baselines.BASELINES`.
        horizon: steps H.

    Returns:
        ``(residual, exists)``: (T, H, 7) ``f[t+h-1]`` minus the baseline's step h, and (T, H) whether the
        label lies inside the trial.
    """
    pose = torch.from_numpy(sequence.current_pose)  # (T, 7)
    previous = torch.cat([pose[:1], pose[:-1]])  # (T, 7): the pose at t-1, at 0 the pose at 0
    command = torch.from_numpy(last_commands(sequence.current_pose, sequence.next_pose))  # (T, 7)
    predicted = BASELINES[reference](pose, previous, command, horizon).numpy()  # (T, H, 7)
    ahead, exists = future_samples(np.arange(sequence.num_samples), horizon, sequence.num_samples)  # (T, H)
    return sequence.next_pose[ahead] - predicted, exists


def fit_stats(
    sequences: Sequence[TrialSequence], calibration: np.ndarray, reference: str = "last_command", horizon: int = 1
) -> dict[str, np.ndarray]:
    """Mean and standard deviation of state, label pose and calibration, and the scale of the residual target.

    The model learns the labels' residual to the ``reference`` baseline, not centred (an output of zero is
    then that baseline exactly: the untrained model starts there, and a systematic offset is the model's to
    learn), in the label z-units of the paper's metrics, divided per horizon step by the baseline's root mean
    square there: every step weighs alike in the loss, and the baseline's loss is 1 on the training trials.

    Args:
        sequences: the TRAINING trials only.
        calibration: (V, C) calibration of the training views.
        reference: the baseline the target is the residual to.
        horizon: steps H of the target.

    Returns:
        ``{name}_mean`` and ``{name}_std`` float64 arrays for each name of :data:`STAT_NAMES`, and
        ``residual_std`` (H, 7): ``pose_std`` times the step's z-unit root mean square of the residual over the
        labels that exist, 0 for an element whose residual is always 0.
    """
    if not sequences:
        raise ValueError("cannot fit normalisation statistics on an empty set of training trials")
    if reference not in BASELINES:
        raise ValueError(f"reference must be one of {list(BASELINES)}, got {reference!r}")
    state = np.concatenate([s.state for s in sequences])  # (S, D)
    pose = np.concatenate([s.next_pose for s in sequences])  # (S, 7) z-units of the paper: fitted on labels
    stats: dict[str, np.ndarray] = {}
    for name, values in (("state", state), ("pose", pose), ("calibration", calibration)):
        stats[f"{name}_mean"] = values.mean(axis=0)
        stats[f"{name}_std"] = values.std(axis=0)
    squares, counts = np.zeros((horizon, 7)), np.zeros((horizon, 1))
    for sequence in sequences:
        residual, exists = baseline_residuals(sequence, reference, horizon)  # (T, H, 7), (T, H)
        squares += np.where(exists[..., None], residual**2, 0.0).sum(axis=0)
        counts += exists.sum(axis=0)[:, None]
    rms = np.sqrt(squares / np.maximum(counts, 1))  # (H, 7) per step and element, raw units
    # In label z-units (each element by its label's spread, as the paper's metrics are), scaled per step so
    # that the baseline's mean square over the varying elements is 1. Not per element: an element whose
    # residual is tiny but not zero (a quaternion the baseline extrapolates from a rotation that barely
    # drifts) would be blown up to the weight of the position and fill the loss with its noise.
    label_std = np.where(stats["pose_std"] > MIN_STD, stats["pose_std"], 1.0)  # (7,)
    varies = rms > MIN_STD  # (H, 7)
    z_rms = np.sqrt(np.where(varies, (rms / label_std) ** 2, 0.0).sum(axis=1) / np.maximum(varies.sum(axis=1), 1))
    stats["residual_std"] = np.where(varies, label_std * z_rms[:, None], 0.0)  # (H, 7)
    return stats
