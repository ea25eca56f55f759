"""The online band: a trial's own misses re-scale its band, causally; the stream equals the batch."""

from __future__ import annotations

import dataclasses

import numpy as np
from online_helpers import H, trial_predictions

from dlfd_lightning.evaluation.online import OnlineRule, choose_online_rule
from dlfd_lightning.evaluation.online_adapt import OnlineAdaptation
from dlfd_lightning.evaluation.online_band import OnlineBand, choose_band, missed
from dlfd_lightning.evaluation.online_gate import OnlineGate
from dlfd_lightning.evaluation.out_of_fold import Predictions, band_cover


def with_std(pred: Predictions, scale: float) -> Predictions:
    """``pred`` with a band of ``scale`` times each window's true position error (a band too narrow for < 1)."""
    error = np.abs(pred.poses["model"] - pred.true)  # (N, H, 7)
    return dataclasses.replace(pred, std=scale * np.maximum(error, 1e-3) + 0.0)


def test_a_band_too_narrow_widens_until_it_covers() -> None:
    pred = with_std(trial_predictions([1, 2], length=300, scale=0.9, seed=1), 0.3)  # inside 0 .. few % alone
    before = band_cover(pred)[0]
    scale = OnlineBand((0.2,) * H).multipliers(pred)
    assert np.all(scale[pred.t == 0] == 1.0)  # nothing known at a trial's first sample
    after = band_cover(dataclasses.replace(pred, std=pred.std * scale[..., None]))[0]
    assert np.all(before < 60) and np.all(after > before + 20)
    np.testing.assert_array_equal(OnlineBand((0.0,) * H).multipliers(pred), 1.0)  # rate 0: the band as calibrated


def test_a_window_never_sees_its_own_or_later_labels() -> None:
    pred = with_std(trial_predictions([1], length=40, seed=2), 0.5)
    band = OnlineBand((0.3,) * H)
    scale = band.multipliers(pred)
    for t0, h in [(10, 0), (12, 3)]:
        changed = pred.true.copy()
        changed[pred.t == t0, h, 4:] += 50.0  # window t0's step-(h + 1) label: a sure miss, known at t0 + h + 1
        other = band.multipliers(dataclasses.replace(pred, true=changed))
        early = pred.t <= t0 + h
        np.testing.assert_array_equal(other[early, h], scale[early, h])
        assert np.all(other[pred.t == t0 + h + 1, h] > scale[pred.t == t0 + h + 1, h])


def test_the_rule_with_a_band_streams_what_it_gives_on_the_trial() -> None:
    pred = with_std(trial_predictions([5], length=60, scale=0.6, offset=0.05, seed=3), 0.6)
    rule = OnlineRule(
        "adapt_gate",
        OnlineGate((0.2,) * H, (3,) * H),
        OnlineAdaptation((0.95,) * H, (5.0,) * H),
        OnlineBand((0.1,) * H),
    )
    poses = rule.apply(pred)
    stds = rule.band_std(pred, poses)
    assert stds is not None and np.abs(stds - pred.std).max() > 1e-6  # the band moved
    record = rule.record()
    order = np.argsort(pred.t)
    for i in order:
        sent = pred.true[order[pred.t[i] - 1], 0] if pred.t[i] > 0 else None  # f[t-1]
        pose, std = record.step(sent, pred.poses["model"][i], pred.poses["last_command"][i], pred.std[i])
        np.testing.assert_allclose(pose, poses[i], atol=1e-12)
        assert std is not None
        np.testing.assert_allclose(std, stds[i], atol=1e-12)
    assert OnlineRule.from_dict(rule.as_dict()) == rule


def test_the_rate_is_chosen_where_the_trials_are_covered_nearest_95() -> None:
    narrow = with_std(trial_predictions([1, 2, 3], length=200, seed=4), 0.3)
    assert min(choose_band(narrow).rate) > 0  # a band that misses: re-scaled
    honest = dataclasses.replace(narrow, std=np.full_like(narrow.std, 10.0))  # covers everything
    inside = 1.0 - missed(honest.poses["model"], honest.std, honest.true)
    assert inside.min() == 1.0
    assert choose_band(honest).rate == (0.0,) * H  # a band that covers: as calibrated (the smaller rate)
    # a rule for a model with a band re-scales the band around its own shipped poses
    rule = choose_online_rule(narrow, "adapt")
    assert rule.band == choose_band(narrow.with_pose("shipped", rule.apply(narrow)), "shipped")
    assert choose_online_rule(dataclasses.replace(narrow, std=None), "adapt").band is None
