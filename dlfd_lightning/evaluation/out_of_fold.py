"""Out-of-fold figures of a cross-validation: every window's predictions, each trial's errors, the paired interval.

A cross-validation scores each trial once, by the model of the fold that held it out. What is kept of a fold is
its :class:`Predictions` (every window's predicted and true poses, the baselines' poses, the band's std), so
every figure below is computed from them after the folds ran, and a new figure needs no retraining:

* :func:`trial_sums`: each trial's summed position error and label count per horizon step, the unit every
  pooled figure and the bootstrap resample;
* :func:`change`: the pooled mean error of a predictor against a reference's on the same labels, ``m / r - 1``;
* :func:`bootstrap_ratio`: the paired bootstrap interval over trials of a pooled ratio: of that change (trials
  drawn with replacement, the model and the reference on the same draw), or of a mean error;
* :func:`band_cover`: the calibrated band's coverage of the position elements, per trial and step;
* :func:`trial_motion`: each trial's speed and the command's lead over the pose: what a losing trial is like.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from dlfd_lightning.core.constants import POS_SLICE, Z95
from dlfd_lightning.core.errors import DatasetError


@dataclasses.dataclass(frozen=True)
class Predictions:
    """Every window of some trials: the model's poses, the band's std, the baselines' poses and the labels.

    Attributes:
        trial: (N,) int trial of each window.
        t: (N,) int its sample index within the trial.
        true: (N, H, 7) float64 the commanded poses that followed (the labels).
        mask: (N, H) bool where the label exists (t + h inside the trial).
        poses: predictor -> (N, H, 7) float64 its poses (``model`` and every baseline).
        std: (N, H, 7) float64 the model's calibrated band std, or None for a model without a band.
    """

    trial: np.ndarray
    t: np.ndarray
    true: np.ndarray
    mask: np.ndarray
    poses: Mapping[str, np.ndarray]
    std: np.ndarray | None = None

    def save(self, path: Path) -> None:
        """Write them to ``path`` (a compressed ``.npz``), atomically."""
        arrays = {"trial": self.trial, "t": self.t, "true": self.true, "mask": self.mask}
        arrays.update({f"pose/{name}": pose for name, pose in self.poses.items()})
        if self.std is not None:
            arrays["std"] = self.std
        tmp = path.with_name(path.name + ".part")
        with tmp.open("wb") as file:
            np.savez_compressed(file, **arrays)  # type: ignore[arg-type]
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> Predictions:
        """Read what :meth:`save` wrote.

        Raises:
            DatasetError: Naming the file when it is not such a file.
        """
        try:
            with np.load(path) as arrays:
                data = {key: arrays[key] for key in arrays.files}
        except (OSError, ValueError, EOFError) as err:
            raise DatasetError(f"{path}: not a predictions file ({err})") from err
        missing = sorted({"trial", "t", "true", "mask"} - set(data))
        if missing:
            raise DatasetError(f"{path}: not a predictions file (no {missing})")
        poses = {key.removeprefix("pose/"): value for key, value in data.items() if key.startswith("pose/")}
        return cls(data["trial"], data["t"], data["true"], data["mask"], poses, data.get("std"))

    def select(self, trials: np.ndarray | list[int]) -> Predictions:
        """The windows of ``trials`` alone."""
        keep = np.isin(self.trial, np.asarray(trials))
        poses = {name: pose[keep] for name, pose in self.poses.items()}
        std = self.std[keep] if self.std is not None else None
        return Predictions(self.trial[keep], self.t[keep], self.true[keep], self.mask[keep], poses, std)

    def with_pose(self, name: str, pose: np.ndarray) -> Predictions:
        """A copy with one more predictor's (N, H, 7) poses."""
        return dataclasses.replace(self, poses={**self.poses, name: pose})


def concatenate(parts: list[Predictions]) -> Predictions:
    """The windows of several folds in one (every part must hold the same predictors)."""
    names = set(parts[0].poses)
    if any(set(p.poses) != names for p in parts):
        raise DatasetError(f"folds hold different predictors: {[sorted(p.poses) for p in parts]}")
    with_std = [p.std is not None for p in parts]
    std = np.concatenate([p.std for p in parts if p.std is not None]) if all(with_std) else None
    return Predictions(
        np.concatenate([p.trial for p in parts]),
        np.concatenate([p.t for p in parts]),
        np.concatenate([p.true for p in parts]),
        np.concatenate([p.mask for p in parts]),
        {name: np.concatenate([p.poses[name] for p in parts]) for name in sorted(names)},
        std,
    )


def position_errors(pose: np.ndarray, true: np.ndarray) -> np.ndarray:
    """(N, H, 7) x 2 -> (N, H) Euclidean position error, mm."""
    return np.linalg.norm(pose[..., POS_SLICE] - true[..., POS_SLICE], axis=-1)


def sum_by_trial(trial: np.ndarray, *values: np.ndarray) -> tuple[np.ndarray, ...]:
    """(N,) each window's trial and (N, H) values per window -> (T,) the trials, ascending, and each (T, H) sum."""
    trials = np.unique(trial)
    index = np.searchsorted(trials, trial)  # (N,) each window's row
    sums = []
    for value in values:
        total = np.zeros((len(trials), *value.shape[1:]))
        np.add.at(total, index, value)
        sums.append(total)
    return (trials, *sums)


def trial_sums(pred: Predictions, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each trial's summed position error of predictor ``name`` and its label count, per step.

    Returns:
        (T,) the trials in ascending order, (T, H) the summed error (mm), (T, H) the number of labels.
    """
    errors = np.where(pred.mask, position_errors(pred.poses[name], pred.true), 0.0)  # (N, H)
    trials, sums, counts = sum_by_trial(pred.trial, errors, pred.mask.astype(float))
    return trials, sums, counts


def change(model_sums: np.ndarray, reference_sums: np.ndarray) -> np.ndarray:
    """(T, H) x 2 summed errors on the same labels -> (H,) pooled ``mean(model) / mean(reference) - 1``."""
    return model_sums.sum(0) / reference_sums.sum(0) - 1.0


def bootstrap_ratio(
    numerator: np.ndarray, denominator: np.ndarray, level: float = 0.95, draws: int = 10000, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """The bootstrap interval over trials of a pooled ratio ``sum(numerator) / sum(denominator)``, per step.

    Each draw takes T trials with replacement, the same ones for both (paired: a trial's own difficulty is
    in both and cancels), and computes the ratio of the drawn trials' totals; the interval is the draws'
    ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles. With a model's and its reference's summed errors
    this is the interval of ``1 +`` :func:`change`; with summed errors and label counts, of the mean error.

    Args:
        numerator: (T, H) each trial's total of the numerator.
        denominator: (T, H) the same trials' totals of the denominator.
        level: The interval's coverage.
        draws: Bootstrap resamples.
        seed: Seed of the resamples.

    Returns:
        (H,) the lower and (H,) the upper end.
    """
    n_trials = numerator.shape[0]
    picks = np.random.default_rng(seed).integers(0, n_trials, size=(draws, n_trials))  # (D, T)
    weights = np.zeros((draws, n_trials))
    np.add.at(weights, (np.arange(draws)[:, None], picks), 1.0)  # (D, T) each trial's multiplicity
    ratios = (weights @ numerator) / (weights @ denominator)  # (D, H)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(ratios, [tail, 1.0 - tail], axis=0)
    return low, high


def trial_motion(pred: Predictions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each trial's mean speed of Arm 2 and the mean lead of its command over its pose, from the baselines.

    At step 1 the baselines give them without the raw kinematics: ``constant_velocity - persistence`` is the
    last measured step ``d[t] - d[t-1]`` and ``last_command - constant_velocity`` the lead ``f[t-1] - d[t]``.

    Returns:
        (T,) the trials, (T,) the mean speed (mm per sample), (T,) the mean lead (mm).
    """
    step = pred.poses["constant_velocity"][:, 0, POS_SLICE] - pred.poses["persistence"][:, 0, POS_SLICE]
    lead = pred.poses["last_command"][:, 0, POS_SLICE] - pred.poses["constant_velocity"][:, 0, POS_SLICE]
    norms = np.linalg.norm(np.stack([step, lead], axis=1), axis=-1)  # (N, 2) |step|, |lead|
    trials, totals, counts = sum_by_trial(pred.trial, norms, np.ones((len(norms), 1)))
    means = totals / counts  # (T, 2)
    return trials, means[:, 0], means[:, 1]


def band_cover(pred: Predictions, name: str = "model") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The band's coverage of the position elements (% inside ``pose +- Z95 * std``), pooled and per trial.

    Returns:
        (H,) pooled %, (T,) trials, (T, H) each trial's %.

    Raises:
        DatasetError: If the predictions hold no band.
    """
    if pred.std is None:
        raise DatasetError("the predictions hold no band (the model gives no std)")
    error = np.abs(pred.poses[name][..., POS_SLICE] - pred.true[..., POS_SLICE])  # (N, H, 3)
    inside = (error <= Z95 * pred.std[..., POS_SLICE]).sum(-1).astype(float)  # (N, H) elements inside
    trials, per_trial, per_count = sum_by_trial(pred.trial, np.where(pred.mask, inside, 0.0), 3.0 * pred.mask)
    pooled = 100.0 * per_trial.sum(0) / np.maximum(per_count.sum(0), 1.0)
    return pooled, trials, 100.0 * per_trial / np.maximum(per_count, 1.0)
