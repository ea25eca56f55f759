"""The shipped predictor's row in ``fit``'s and ``test``'s report: the model with its online rule applied.

The online rule needs each trial's record, so it is scored on every window of a stage at once (the batch
tables score the raw model). Printed per step, the model and the shipped predictor beside the baselines (mean
position error, its change against ``last_command``, the worst trial), then per trial; written to
``<stage>_shipped.json`` beside the other tables.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dlfd_lightning.core.results import report_result
from dlfd_lightning.evaluation.baselines import BASELINES
from dlfd_lightning.evaluation.metrics import reported_steps
from dlfd_lightning.evaluation.out_of_fold import Predictions, band_cover, trial_sums
from dlfd_lightning.training.predicting import predict_loader

REFERENCE = "last_command"


def shipped_table(pred: Predictions, steps: Iterable[int]) -> dict[str, Any]:
    """Per step, every predictor's mean error (mm), change against ``last_command`` and worst trial; per trial too."""
    names = [n for n in ("model", "shipped", *BASELINES) if n in pred.poses]
    sums = {}
    trials, counts = np.empty(0), np.empty(0)
    for name in names:
        trials, sums[name], counts = trial_sums(pred, name)
    ref = sums[REFERENCE]
    pooled: dict[str, dict[str, Any]] = {}
    for name in names:
        per_trial = sums[name] / np.maximum(ref, 1e-300) - 1.0  # (T, H)
        for step in steps:
            h = step - 1
            worst = int(np.argmax(per_trial[:, h]))
            pooled.setdefault(name, {})[f"step {step}"] = {
                "error_mm": float(sums[name][:, h].sum() / counts[:, h].sum()),
                "change": float(sums[name][:, h].sum() / ref[:, h].sum() - 1.0),
                "worst_change": float(per_trial[worst, h]),
                "worst_trial": int(trials[worst]),
            }
    by_trial = {
        int(t): {n: [float(sums[n][i, s - 1] / ref[i, s - 1] - 1.0) for s in steps] for n in ("model", "shipped")}
        for i, t in enumerate(trials)
    }
    return {"steps": list(steps), "pooled": pooled, "by_trial": by_trial}


def format_shipped(table: Mapping[str, Any], title: str, rule: str) -> str:
    """The table as fixed-width text: a block of predictors per step, then the trials' changes."""
    lines = [f"{title}: the shipped predictor (online rule {rule}) beside the model and the baselines"]
    lines.append(f"{'step':<6}{'predictor':<20}{'error (mm)':>12}{'vs ' + REFERENCE:>18}{'worst trial':>22}")
    for step in table["steps"]:
        for name, by_step in table["pooled"].items():
            r = by_step[f"step {step}"]
            worst = f"{100 * r['worst_change']:+.1f}% ({r['worst_trial']})"
            lines.append(f"{step:<6}{name:<20}{r['error_mm']:>12.4g}{100 * r['change']:>+17.1f}%{worst:>22}")
    header = "".join(f"{f'step {s}: model / shipped':>30}" for s in table["steps"])
    lines += ["", f"{title} one by one: change against {REFERENCE}", f"{'trial':<8}{header}"]
    for trial, values in table["by_trial"].items():
        cells = (
            f"{f'{100 * m:+.1f}% / {100 * s:+.1f}%':>30}"
            for m, s in zip(values["model"], values["shipped"], strict=True)
        )
        lines.append(f"{trial:<8}" + "".join(cells))
    for step, band in table.get("band", {}).items():
        lines.append(f"band around the shipped poses, {step}: {band['cover']:.1f}% covered (lowest trial "
                     f"{band['lowest']:.1f}%, {band['lowest_trial']})")  # fmt: skip
    return "\n".join(lines)


def report_shipped(task: Any, loaders: Mapping[str, Any], folder: Path | None) -> dict[str, dict[str, Any]]:
    """Score the task's shipped predictor on each stage's loader; print it and write ``<stage>_shipped.json``."""
    rule = task.online_rule()
    titles = {"val": "Validation trials", "test": "Test trials"}
    tables = {}
    for stage, loader in loaders.items():
        pred = predict_loader(task, loader)
        pred = pred.with_pose("shipped", rule.apply(pred))
        tables[stage] = shipped_table(pred, reported_steps(task.spec.horizon))
        if pred.std is not None:  # the band sent with the shipped poses: its coverage pooled and per trial
            shipped_band = dataclasses.replace(pred, std=rule.band_std(pred, pred.poses["shipped"]))
            pooled, trials, per_trial = band_cover(shipped_band, "shipped")
            tables[stage]["band"] = {
                f"step {s}": {"cover": float(pooled[s - 1]), "lowest": float(per_trial[:, s - 1].min()),
                              "lowest_trial": int(trials[np.argmin(per_trial[:, s - 1])])}
                for s in tables[stage]["steps"]
            }  # fmt: skip
        report_result(format_shipped(tables[stage], titles.get(stage, stage), rule.describe()))
        if folder is not None:
            (folder / f"{stage}_shipped.json").write_text(
                json.dumps({"rule": rule.as_dict(), **tables[stage]}, indent=1)
            )
    return tables
