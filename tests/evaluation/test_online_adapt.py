"""Online adaptation: the trial's own record re-weights the correction, causally, batch equal to stream."""

from __future__ import annotations

import numpy as np
import pytest
from online_helpers import H, trial_predictions

from dlfd_lightning.evaluation.online_adapt import OnlineAdaptation, choose_adaptation
from dlfd_lightning.evaluation.online_record import OnlineRecord
from dlfd_lightning.evaluation.out_of_fold import Predictions, trial_sums


def test_without_a_record_the_model_is_unchanged() -> None:
    pred = trial_predictions([1], length=8)
    theta = OnlineAdaptation((0.98,) * H, (25.0,) * H).theta(pred)
    first = pred.t == 0  # nothing is known at a trial's first sample
    np.testing.assert_array_equal(theta[first, :, 0], 1.0)
    np.testing.assert_allclose(
        OnlineAdaptation((0.98,) * H, (25.0,) * H).apply(pred)[first], pred.poses["model"][first]
    )


def test_it_learns_the_trials_scale_and_offset() -> None:
    pred = trial_predictions([1, 2], length=200, scale=0.5)
    theta = OnlineAdaptation((1.0,) * H, (5.0,) * H).theta(pred)
    late = pred.t > 150
    np.testing.assert_allclose(theta[late, :, 0], 0.5, atol=0.02)  # the correction was twice too large
    with_offset = trial_predictions([1], length=200, scale=0.8, offset=0.3)
    theta = OnlineAdaptation((1.0,) * H, (5.0,) * H, offset=True).theta(with_offset)
    late = with_offset.t > 150
    np.testing.assert_allclose(theta[late, :, 0], 0.8, atol=0.03)
    np.testing.assert_allclose(theta[late, :, 1:], 0.3, atol=0.03)
    # the adapted forecast is then better than the model, per trial
    adapted = with_offset.with_pose("adapted", OnlineAdaptation((1.0,) * H, (5.0,) * H, offset=True).apply(with_offset))
    _, model_sums, _ = trial_sums(adapted, "model")
    _, adapted_sums, _ = trial_sums(adapted, "adapted")
    assert np.all(adapted_sums < 0.5 * model_sums)


def test_a_window_never_sees_its_own_or_later_labels() -> None:
    pred = trial_predictions([1], length=40)
    adaptation = OnlineAdaptation((0.95,) * H, (5.0,) * H, offset=True)
    theta = adaptation.theta(pred)
    for t0, h in [(10, 0), (10, 2), (25, 3)]:
        changed = pred.true.copy()
        # the step-(h + 1) label of window t0 is f[t0 + h], known from sample t0 + h + 1 on
        changed[(pred.t == t0), h, 4:] += 5.0
        other = OnlineAdaptation.theta(adaptation, Predictions(pred.trial, pred.t, changed, pred.mask, pred.poses))
        unchanged = pred.t <= t0 + h
        np.testing.assert_array_equal(other[unchanged, h], theta[unchanged, h])
        assert not np.allclose(other[pred.t == t0 + h + 1, h], theta[pred.t == t0 + h + 1, h])


@pytest.mark.parametrize("offset", [False, True])
def test_the_stream_equals_the_batch(offset: bool) -> None:
    pred = trial_predictions([3], length=50, scale=0.7, offset=0.1, seed=4)
    adaptation = OnlineAdaptation((0.9, 0.95, 0.98, 1.0), (5.0, 25.0, 100.0, 5.0), offset)
    batch = adaptation.apply(pred)
    record = OnlineRecord(adaptation)
    order = np.argsort(pred.t)
    for i in order:
        t = pred.t[i]
        sent = pred.true[order[t - 1], 0] if t > 0 else None  # f[t-1]: the step-1 label of window t-1
        streamed, _ = record.step(sent, pred.poses["model"][i], pred.poses["last_command"][i])
        np.testing.assert_allclose(streamed, batch[i], atol=1e-12)


def test_the_weight_stays_in_range_and_the_choice_follows_the_trials() -> None:
    # a model whose correction points the wrong way: the weight stops at 0, the baseline exactly
    wrong = trial_predictions([1], length=120, scale=-1.0)
    theta = OnlineAdaptation((1.0,) * H, (5.0,) * H).theta(wrong)
    assert theta[..., 0].min() == 0.0 and theta[wrong.t > 100, :, 0].max() == 0.0
    # chosen on trials where the model is twice too bold: a setting that learns it quickly (a weak prior)
    bold = trial_predictions([1, 2, 3], length=120, scale=0.5, seed=2)
    chosen = choose_adaptation(bold, forgettings=(0.98, 1.0), priors=(5.0, 400.0))
    assert chosen.prior == (5.0,) * H
    honest = trial_predictions([1, 2, 3], length=120, scale=1.0, seed=2)
    _, model_sums, _ = trial_sums(honest, "model")
    kept = honest.with_pose("adapted", choose_adaptation(honest).apply(honest))
    _, kept_sums, _ = trial_sums(kept, "adapted")
    assert np.all(kept_sums <= 1.05 * model_sums)  # a model that is right loses little to its adaptation
