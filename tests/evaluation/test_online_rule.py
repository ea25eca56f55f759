"""The online rule: its parts match its kind, it round-trips as plain data and through a task's buffers."""

from __future__ import annotations

import json

import pytest

from dlfd_lightning.evaluation.online import ONLINE_KINDS, OnlineRule
from dlfd_lightning.evaluation.online_adapt import OnlineAdaptation
from dlfd_lightning.evaluation.online_band import OnlineBand
from dlfd_lightning.evaluation.online_gate import OnlineGate
from dlfd_lightning.tasks.online_settings import OnlineSettings

GATE = OnlineGate((0.1, 0.2), (0, 25))
ADAPT = OnlineAdaptation((0.9, 0.98), (5.0, 100.0))
OFFSET = OnlineAdaptation((0.9, 0.98), (5.0, 100.0), offset=True)
BAND = OnlineBand((0.05, 0.1))
RULES = [
    OnlineRule(),
    OnlineRule("gate", GATE),
    OnlineRule("adapt", None, ADAPT, BAND),
    OnlineRule("adapt_gate", GATE, ADAPT),
    OnlineRule("adapt_offset", None, OFFSET),
    OnlineRule("adapt_offset_gate", GATE, OFFSET, BAND),
]


@pytest.mark.parametrize("rule", RULES, ids=lambda r: r.kind)
def test_a_rule_round_trips_as_json_and_as_a_tasks_buffers(rule: OnlineRule) -> None:
    assert OnlineRule.from_dict(json.loads(json.dumps(rule.as_dict()))) == rule
    settings = OnlineSettings(2)
    settings.store(rule)
    assert settings.rule() == rule
    fresh = OnlineSettings(2)
    fresh.load_state_dict(settings.state_dict())  # what a checkpoint carries
    assert fresh.rule() == rule
    assert rule.describe().startswith(rule.kind)


def test_every_kind_is_covered_and_a_rule_needs_exactly_its_parts() -> None:
    assert sorted(r.kind for r in RULES) == sorted(ONLINE_KINDS)
    with pytest.raises(ValueError, match="needs exactly its own settings"):
        OnlineRule("gate")
    with pytest.raises(ValueError, match="needs exactly its own settings"):
        OnlineRule("adapt", GATE, ADAPT)
    with pytest.raises(ValueError, match="learns an offset exactly when its kind says so"):
        OnlineRule("adapt", None, OFFSET)
    with pytest.raises(ValueError, match="keeps the band as it is"):
        OnlineRule("none", band=BAND)
    with pytest.raises(ValueError, match="different horizons"):
        OnlineRule("adapt_gate", OnlineGate((0.1,), (0,)), ADAPT)
    with pytest.raises(ValueError, match="online must be one of"):
        OnlineRule("gates")
    with pytest.raises(ValueError, match="the online rule has 2 steps; the task predicts 3"):
        OnlineSettings(3).store(RULES[1])
