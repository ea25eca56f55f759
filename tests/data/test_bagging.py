"""Bootstrap resampling for bagging: by trial (the default), by window, and the member on all data."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from dlfd_lightning.data.bagging import bootstrap_trials, member_windows

TRIALS = [3, 5, 8, 13, 21, 34]
# the trial of each of 14 training windows, in dataset order (trials have different lengths)
WINDOW_TRIALS = np.array([3, 3, 5, 5, 5, 8, 13, 13, 21, 21, 21, 21, 34, 34])


def test_a_trial_resample_draws_as_many_trials_with_replacement() -> None:
    draws = [bootstrap_trials(TRIALS, seed) for seed in range(1, 21)]
    for draw in draws:
        assert len(draw) == len(TRIALS) and set(draw) <= set(TRIALS) and draw == sorted(draw)
    # with replacement: some draws repeat a trial and leave another out (6 of 6 distinct has p = 1.5%)
    assert sum(len(set(d)) < len(TRIALS) for d in draws) >= 15
    assert len({tuple(d) for d in draws}) >= 15  # each seed its own resample


def test_a_resample_is_fixed_by_its_seed() -> None:
    assert bootstrap_trials(TRIALS, 4) == bootstrap_trials(TRIALS, 4)
    np.testing.assert_array_equal(
        member_windows(WINDOW_TRIALS, "window", 7), member_windows(WINDOW_TRIALS, "window", 7)
    )


def test_a_trial_resample_serves_every_window_of_a_drawn_trial_once_per_draw() -> None:
    for seed in range(1, 11):
        indices = member_windows(WINDOW_TRIALS, "trial", seed)
        drawn = Counter(bootstrap_trials(sorted(set(WINDOW_TRIALS.tolist())), seed))
        served = Counter(indices.tolist())
        for window, trial in enumerate(WINDOW_TRIALS.tolist()):
            assert served[window] == drawn[trial]  # 0 for a trial not drawn
        assert len(indices) == sum(drawn[t] for t in WINDOW_TRIALS.tolist())


def test_a_window_resample_draws_windows_with_replacement() -> None:
    indices = member_windows(WINDOW_TRIALS, "window", 2)
    assert len(indices) == len(WINDOW_TRIALS) and indices.min() >= 0 and indices.max() < len(WINDOW_TRIALS)
    assert len(set(indices.tolist())) < len(WINDOW_TRIALS)  # some window twice, some not at all


def test_the_member_on_all_data_sees_every_window_once() -> None:
    np.testing.assert_array_equal(member_windows(WINDOW_TRIALS, None, 1), np.arange(len(WINDOW_TRIALS)))


def test_every_window_can_be_drawn_and_indices_are_int64() -> None:
    drawn = np.concatenate([member_windows(WINDOW_TRIALS, "window", seed) for seed in range(1, 30)])
    assert set(drawn.tolist()) == set(range(len(WINDOW_TRIALS)))  # the first and the last window too
    for bootstrap in ("trial", "window", None):
        assert member_windows(WINDOW_TRIALS, bootstrap, 1).dtype == np.int64


def test_bad_resamples_are_refused() -> None:
    with pytest.raises(ValueError, match=r"bootstrap must be one of \['trial', 'window'\] or None, got 'trials'"):
        member_windows(WINDOW_TRIALS, "trials", 1)
    with pytest.raises(ValueError, match=r"^cannot draw a bootstrap resample from no trials$"):
        bootstrap_trials([], 1)


def test_a_recency_half_life_draws_the_newest_trials_more() -> None:
    trials = list(range(1, 41))
    counts = np.zeros(41)
    for seed in range(200):
        np.add.at(counts, bootstrap_trials(trials, seed, recency=10.0), 1)
    newest, older = counts[31:41].sum(), counts[21:31].sum()  # the 10 newest against the 10 before them
    assert 1.6 < newest / older < 2.5  # ten trials older: half as often
    assert counts[1:11].sum() < 0.2 * newest
    uniform = np.zeros(41)
    for seed in range(200):
        np.add.at(uniform, bootstrap_trials(trials, seed), 1)
    assert 0.8 < uniform[31:41].sum() / uniform[21:31].sum() < 1.25
    with pytest.raises(ValueError, match="recency must be a positive half-life"):
        bootstrap_trials(trials, 0, recency=0.0)
