"""A cross-validation's held-out windows in one, with every learnt predictor each fold chose on its validation trials.

:func:`collect` reads each fold's predictions (:mod:`~dlfd_lightning.apps.cv.run`) and adds the deferred, gated,
adapted and blanked predictors and the rule the fold's fit shipped; :mod:`~dlfd_lightning.apps.cv.report`
scores them.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping

import numpy as np

from dlfd_lightning.apps.cv.config import CrossValidation, predictions_path, rule_path
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.evaluation.deferral import Deferral, choose_deferral
from dlfd_lightning.evaluation.online import OnlineRule
from dlfd_lightning.evaluation.online_adapt import OnlineAdaptation, choose_adaptation
from dlfd_lightning.evaluation.online_band import choose_band
from dlfd_lightning.evaluation.online_gate import OnlineGate, choose_gate
from dlfd_lightning.evaluation.out_of_fold import Predictions, concatenate

REFERENCE = "last_command"
"""The baseline every change is measured against: the bar to clear."""
WORST_LIMIT = 0.05
"""How much worse than the baseline a trial may be (the deferral's constraint, the table's mark)."""


@dataclasses.dataclass(frozen=True)
class Collected:
    """Every fold's held-out windows in one, and what each fold chose on its own validation trials.

    Attributes:
        pred: the out-of-fold predictions, with the ``deferred``, ``gated`` and (``--blank``) blanked poses.
        deferrals: fold -> its :class:`~dlfd_lightning.evaluation.deferral.Deferral`.
        gates: fold -> its :class:`~dlfd_lightning.evaluation.online_gate.OnlineGate`.
        held: fold -> its held-out trials.
        adaptations: (fold, predictor) -> the fold's
            :class:`~dlfd_lightning.evaluation.online_adapt.OnlineAdaptation` of ``adapted`` or ``adapted_offset``.
        stds: predictor -> the (N, H, 7) band it sends where it re-scales the model's online
            (:class:`~dlfd_lightning.evaluation.online_band.OnlineBand`): ``shipped``, ``adapted_gated``.
    """

    pred: Predictions
    deferrals: Mapping[int, Deferral]
    gates: Mapping[int, OnlineGate]
    held: Mapping[int, list[int]]
    adaptations: Mapping[tuple[int, str], OnlineAdaptation]
    stds: Mapping[str, np.ndarray]


def collect(cv: CrossValidation) -> Collected:
    """Every fold's held-out windows in one, with the deferred, gated and blanked predictors.

    Raises:
        DatasetError: If a fold has not been predicted, or its blanked run predicted other windows.
    """
    parts, deferrals, gates, held = [], {}, {}, {}
    std_parts: dict[str, list[np.ndarray | None]] = {}
    adaptations: dict[tuple[int, str], OnlineAdaptation] = {}
    for fold, held_out in cv.held_out().items():
        held[fold] = held_out
        test = _load(cv, fold, "model", "test")
        val = _load(cv, fold, "model", "val")
        deferrals[fold] = choose_deferral(val, REFERENCE, WORST_LIMIT)
        test = test.with_pose("deferred", deferrals[fold].apply(test.poses["model"], test.poses[REFERENCE], test.std))
        gates[fold] = choose_gate(val, "model", REFERENCE, WORST_LIMIT)
        test = test.with_pose("gated", gates[fold].apply(test, "model", REFERENCE))
        for name, offset in (("adapted", False), ("adapted_offset", True)):
            adaptation = choose_adaptation(val, "model", REFERENCE, WORST_LIMIT, offset=offset)
            adaptations[fold, name] = adaptation
            test = test.with_pose(name, adaptation.apply(test, "model", REFERENCE))
            val = val.with_pose(name, adaptation.apply(val, "model", REFERENCE))
        adapted_gate = choose_gate(val, "adapted", REFERENCE, WORST_LIMIT)
        test = test.with_pose("adapted_gated", adapted_gate.apply(test, "adapted", REFERENCE))
        offset_gate = choose_gate(val, "adapted_offset", REFERENCE, WORST_LIMIT)
        test = test.with_pose("adapted_offset_gated", offset_gate.apply(test, "adapted_offset", REFERENCE))
        if test.std is not None:  # the band re-scaled online around the adapted, gated poses
            val = val.with_pose("adapted_gated", adapted_gate.apply(val, "adapted", REFERENCE))
            val = val.with_pose("adapted_offset_gated", offset_gate.apply(val, "adapted_offset", REFERENCE))
            for name in ("adapted_gated", "adapted_offset_gated"):
                scale = choose_band(val, name).multipliers(test, name)  # (N, H)
                std_parts.setdefault(name, []).append(test.std * scale[..., None])

        shipped = shipped_rule(cv, fold)
        if shipped is not None:
            test = test.with_pose("shipped", shipped.apply(test, "model", REFERENCE))
            std_parts.setdefault("shipped", []).append(shipped.band_std(test, test.poses["shipped"]))
        if cv.blank:
            blank = _load(cv, fold, "blank", "test")
            if not (np.array_equal(blank.trial, test.trial) and np.array_equal(blank.t, test.t)):
                raise DatasetError(f"fold {fold}: the blanked run predicted other windows than the model")
            deferral = choose_deferral(_load(cv, fold, "blank", "val"), REFERENCE, WORST_LIMIT)
            test = test.with_pose("blank", blank.poses["model"])
            deferred = deferral.apply(blank.poses["model"], blank.poses[REFERENCE], blank.std)
            test = test.with_pose("blank_deferred", deferred)
        parts.append(test)
    stds = {
        name: np.concatenate([std for std in found if std is not None])
        for name, found in std_parts.items()
        if len(found) == len(parts) and all(std is not None for std in found)
    }
    return Collected(concatenate(parts), deferrals, gates, held, adaptations, stds)


def shipped_rule(cv: CrossValidation, fold: int) -> OnlineRule | None:
    """The online rule fold ``fold``'s fit chose and shipped in its checkpoint; None where it ships none."""
    path = rule_path(cv.out, fold, "model")
    rule = OnlineRule.from_dict(json.loads(path.read_text())) if path.is_file() else None
    return rule if rule is not None and rule.kind != "none" else None


def _load(cv: CrossValidation, fold: int, row: str, stage: str) -> Predictions:
    path = predictions_path(cv.out, fold, row, stage)
    if not path.is_file():
        raise DatasetError(f"fold {fold}: {path} is missing: run the cross-validation to the end first")
    return Predictions.load(path)
