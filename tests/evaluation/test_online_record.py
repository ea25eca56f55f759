"""The online rule one sample at a time: equal to the whole-trial rule, a skipped sample is a masked one, and a value
that is not finite is refused with the record kept exactly as it was, whatever sequence of faults arrives."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from online_helpers import H, trial_predictions

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.evaluation.online import OnlineRule
from dlfd_lightning.evaluation.online_adapt import OnlineAdaptation
from dlfd_lightning.evaluation.online_band import OnlineBand
from dlfd_lightning.evaluation.online_gate import OnlineGate
from dlfd_lightning.evaluation.online_record import OnlineRecord
from dlfd_lightning.evaluation.out_of_fold import Predictions

ADAPT = OnlineAdaptation((0.9, 0.95, 0.98, 1.0), (5.0, 25.0, 100.0, 5.0))
GATE = OnlineGate((0.2, 0.0, 0.4, 0.1), (0, 3, 2, 0))  # soft shares, a switch, warmups
BAND = OnlineBand((0.1, 0.2, 0.05, 0.3))
RULES = {
    "gate": OnlineRule("gate", GATE, None, BAND),
    "adapt": OnlineRule("adapt", None, ADAPT, BAND),
    "adapt_offset_gate": OnlineRule("adapt_offset_gate", GATE, dataclasses.replace(ADAPT, offset=True), BAND),
}


def banded(length: int = 60, seed: int = 3) -> Predictions:
    """One trial whose model corrects twice too much, off by a steady amount (about as good as the baseline: the
    gate's shares move), with a band too narrow."""
    pred = trial_predictions([5], length=length, scale=0.5, offset=0.05, seed=seed)
    error = np.abs(pred.poses["model"] - pred.true)
    return dataclasses.replace(pred, std=0.6 * np.maximum(error, 1e-3))


def label(pred: Predictions, t: int) -> np.ndarray | None:
    """f[t-1], the command sent before sample t: window t-1's step-1 label (None at t = 0)."""
    return pred.true[pred.t == t - 1][0, 0] if t > 0 else None


def streamed(rule: OnlineRule, pred: Predictions, skipped: tuple[int, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """(T, H, 7) poses and stds of the record over the trial in time order, NaN at the skipped samples."""
    record = rule.record()
    poses, stds = np.full(pred.true.shape, np.nan), np.full(pred.true.shape, np.nan)
    for i in np.argsort(pred.t):
        t = int(pred.t[i])
        if t in skipped:
            record.skip()
            continue
        assert pred.std is not None
        model, base = pred.poses["model"][i], pred.poses["last_command"][i]
        poses[t], stds[t] = record.step(label(pred, t), model, base, pred.std[i])
    return poses, stds


@pytest.mark.parametrize("kind", list(RULES))
def test_the_record_streams_what_the_rule_gives_on_the_whole_trial(kind: str) -> None:
    pred, rule = banded(), RULES[kind]
    poses, stds = streamed(rule, pred)
    want = rule.apply(pred)
    want_std = rule.band_std(pred, want)
    assert want_std is not None and np.abs(want - pred.poses["model"]).max() > 1e-3  # the rule acts
    assert np.abs(want_std - pred.std).max() > 1e-6  # and so does the band
    np.testing.assert_allclose(poses, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(stds, want_std, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", list(RULES))
def test_a_skipped_sample_is_a_window_and_a_label_that_never_arrive(kind: str) -> None:
    """skip() at t0 and t0 + 1 = the whole-trial rule with those windows' labels and the labels f[t0 - 1], f[t0]
    masked: the record neither learns from the missing ones nor lets them stop its forgetting."""
    pred, rule, skipped = banded(), RULES[kind], (20, 21)
    poses, stds = streamed(rule, pred, skipped)
    mask = pred.mask.copy()
    for t0 in skipped:
        mask[pred.t == t0] = False
        for h in range(H):  # f[t0 - 1] is the step-(h + 1) label of window t0 - 1 - h
            mask[pred.t == t0 - 1 - h, h] = False
    masked = dataclasses.replace(pred, mask=mask)
    want = rule.apply(masked)
    kept = ~np.isin(np.arange(len(poses)), skipped)
    np.testing.assert_allclose(poses[kept], want[kept], rtol=0, atol=1e-12)
    want_std = rule.band_std(masked, want)
    assert want_std is not None
    np.testing.assert_allclose(stds[kept], want_std[kept], rtol=0, atol=1e-12)
    assert np.abs(want[kept] - rule.apply(pred)[kept]).max() > 1e-9  # the masks mattered


def test_a_record_of_no_part_needs_its_horizon_and_passes_the_model_through() -> None:
    with pytest.raises(ValueError, match=r"needs one horizon for its parts, got \[\]"):
        OnlineRule().record()
    with pytest.raises(ValueError, match=r"got \[2, 4\]"):
        OnlineRecord(ADAPT, horizon=2)
    pred = banded(length=5)
    pose, std = OnlineRule().record(horizon=H).step(None, pred.poses["model"][0], pred.poses["last_command"][0])
    np.testing.assert_array_equal(pose, pred.poses["model"][0])
    assert std is None


FIELDS = ("command", "forecast", "baseline", "std")


def _bad_inputs(pred: Predictions, i: int, field: str, where: int, value: float) -> tuple[np.ndarray | None, ...]:
    """Window i's inputs with one value of ``field`` replaced (at flat index ``where``, wrapped)."""
    assert pred.std is not None
    t = int(pred.t[i])
    inputs = [label(pred, t), pred.poses["model"][i].copy(), pred.poses["last_command"][i].copy(), pred.std[i].copy()]
    bad = inputs[FIELDS.index(field)]
    assert bad is not None
    bad = bad.copy()
    bad.flat[where % bad.size] = value
    inputs[FIELDS.index(field)] = bad
    return tuple(inputs)


@settings(max_examples=40, deadline=None)
@given(
    kind=st.sampled_from(list(RULES)),
    events=st.lists(
        st.tuples(
            st.sampled_from(["good", "good", "skip", *FIELDS]),
            st.integers(0, 10_000),
            st.sampled_from([np.nan, np.inf, -np.inf]),
        ),
        min_size=30,
        max_size=30,
    ),
)
def test_faults_never_reach_the_answer_and_a_refusal_changes_nothing(
    kind: str, events: list[tuple[str, int, float]]
) -> None:
    """A record fed random faults (a NaN or an inf in a label, a forecast, a baseline or a std; skipped samples)
    never answers a value that is not finite, and answers exactly as a twin record fed only the accepted steps."""
    pred, rule = banded(length=30, seed=7), RULES[kind]
    record, twin = rule.record(), rule.record()
    order = np.argsort(pred.t)
    for t, (event, where, value) in enumerate(events):
        i = order[t]
        assert pred.std is not None
        if event == "skip":
            record.skip()
            twin.skip()
            continue
        if event != "good" and not (event == "command" and t == 0):
            with pytest.raises(DatasetError, match=rf"sample {t}: the online record's {event} holds (nan|inf|-inf) at"):
                record.step(*_bad_inputs(pred, i, event, where, value))
        pose, std = record.step(label(pred, t), pred.poses["model"][i], pred.poses["last_command"][i], pred.std[i])
        want, want_std = twin.step(label(pred, t), pred.poses["model"][i], pred.poses["last_command"][i], pred.std[i])
        assert np.isfinite(pose).all() and std is not None and np.isfinite(std).all()
        np.testing.assert_array_equal(pose, want)
        np.testing.assert_array_equal(std, want_std)
