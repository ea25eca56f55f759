"""The split by trial: the seeded draw and the explicit one, checked against the trials on disk."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.sources import TrialSource
from dlfd_lightning.datamodules.settings import Split


def split_trials(
    trials: Sequence[int], test_fraction: float, val_fraction: float, seed: int
) -> tuple[list[int], list[int], list[int]]:
    """Split trial numbers (never frames: frames of one trial are near-duplicates) into train/val/test.

    ``test_fraction`` of all trials go to test, then ``val_fraction`` of the rest to validation (the
    paper's 80/20 with 30% of training for validation by default), drawn by a seeded permutation.
    """
    for name, value in (("test_fraction", test_fraction), ("val_fraction", val_fraction)):
        if not 0 <= value < 1:
            raise DatasetError(f"{name} must lie in [0, 1), got {value}")
    order = [int(t) for t in np.random.default_rng(seed).permutation(sorted(trials))]
    n_test = round(test_fraction * len(order))
    n_val = round(val_fraction * (len(order) - n_test))
    test, val, train = order[:n_test], order[n_test : n_test + n_val], order[n_test + n_val :]
    return sorted(train), sorted(val), sorted(test)


def resolve_split(source: TrialSource, split: Split) -> tuple[list[int], list[int], list[int]]:
    """The (train, val, test) trials of ``split`` in ``source``: its explicit lists, else its seeded draw.

    An explicit empty ``test_trials`` (``[]``) is kept: a model to deploy trains and validates on every trial,
    and is scored out of fold by ``cv`` instead.

    Raises:
        DatasetError: For a trial in two splits, a trial not under ``root``, or an empty split (but that one).
    """
    if split.train_trials is not None and split.val_trials is not None and split.test_trials is not None:
        train, val, test = (sorted(s) for s in (split.train_trials, split.val_trials, split.test_trials))
        overlap = (set(train) & set(val)) | (set(train) & set(test)) | (set(val) & set(test))
        if overlap:
            raise DatasetError(f"trials {sorted(overlap)} appear in more than one of train/val/test")
        source.check_trials([*train, *val, *test])
    else:
        pool = list(split.trials) if split.trials is not None else source.trials()
        source.check_trials(pool)
        train, val, test = split_trials(pool, split.test_fraction, split.val_fraction, split.seed)
    no_test = split.test_trials is not None and not list(split.test_trials)
    for name, numbers in (("train", train), ("val", val), ("test", test)):
        if not numbers and not (name == "test" and no_test):
            raise DatasetError(f"the {name} split is empty; give more trials or change test_fraction/val_fraction")
    return train, val, test
