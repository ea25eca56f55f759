"""The report of a cross-validation: out-of-fold tables per horizon step and per trial, ``cv.md``, ``cv.csv``, PNGs.

Every figure comes from the windows each fold predicted (:mod:`~dlfd_lightning.apps.cv.run`), each trial scored
by the fold that held it out. Predictors:

- ``model``: the recipe;
- ``deferred``: the recipe's correction shrunk toward ``last_command`` by the
  :class:`~dlfd_lightning.evaluation.deferral.Deferral` each fold chose on its own validation trials;
- ``gated``: the recipe gated toward ``last_command`` on each trial's own record so far by the
  :class:`~dlfd_lightning.evaluation.online_gate.OnlineGate` each fold chose on its validation trials;
- ``adapted``: the recipe's correction re-weighted online on each trial's own record by the
  :class:`~dlfd_lightning.evaluation.online_adapt.OnlineAdaptation` each fold chose on its validation trials;
  ``adapted_offset`` with a steady offset learnt as well, ``adapted_gated`` and ``adapted_offset_gated`` each
  of them gated;
- ``blank``: the recipe on blanked images (with ``--blank``), the images' ablation, and ``blank_deferred``;
- ``shipped``: the recipe with the online rule its fit chose on the fold's validation trials and kept in its
  checkpoint (``online:`` in the recipe): what ``predict``, the policies and an export of that model send;
- the three baselines, on the same windows.

Per step: the pooled mean position error (mm), its change against ``last_command`` with the paired bootstrap
interval over trials, the worst trial's change, the share of trials won and, for a model with a band, the
calibrated band's coverage pooled and on its lowest trial.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from dlfd_lightning.apps.cv.collect import REFERENCE, WORST_LIMIT, Collected, collect
from dlfd_lightning.apps.cv.config import CrossValidation
from dlfd_lightning.apps.cv.drift import DRIFT_PREDICTORS, block_changes, drift_table, trial_blocks
from dlfd_lightning.apps.runs import markdown_table, write_csv, write_text
from dlfd_lightning.evaluation.baselines import BASELINES
from dlfd_lightning.evaluation.cv_plots import plot_change_by_trial, plot_drift, plot_error_with_interval
from dlfd_lightning.evaluation.metrics import reported_steps
from dlfd_lightning.evaluation.out_of_fold import (
    Predictions,
    band_cover,
    bootstrap_ratio,
    trial_motion,
    trial_sums,
)

log = logging.getLogger(__name__)


def cv_steps(horizon: int) -> list[int]:
    """The steps the report shows: the usual ones, and 50 (2 s at 25 Hz) when the horizon reaches it."""
    return sorted(set(reported_steps(horizon)) | ({50} if horizon >= 50 else set()))


MODELS: Final = (
    "shipped", "model", "deferred", "gated", "adapted", "adapted_offset", "adapted_gated", "adapted_offset_gated",
    "blank", "blank_deferred",
)  # fmt: skip
"""The learned predictors a report can hold, in table order."""


@dataclasses.dataclass(frozen=True)
class Totals:
    """Every predictor's summed position error per trial and step, computed once for all the report's figures.

    Attributes:
        trials: (T,) the trials, ascending.
        counts: (T, H) each trial's labels per step (the same for every predictor: the same windows).
        sums: predictor -> (T, H) its summed error (mm); the models first, then the baselines.
        changes: predictor -> the (H,) ends of the paired bootstrap interval of its error over the reference's.
    """

    trials: np.ndarray
    counts: np.ndarray
    sums: Mapping[str, np.ndarray]
    changes: Mapping[str, tuple[np.ndarray, np.ndarray]]

    @classmethod
    def of(cls, pred: Predictions) -> Totals:
        """The totals of every predictor of ``pred`` (the baselines strongest first)."""
        names = [*(n for n in MODELS if n in pred.poses), *reversed(list(BASELINES))]
        sums, trials, counts = {}, np.empty(0), np.empty(0)
        for name in names:
            trials, sums[name], counts = trial_sums(pred, name)
        changes = {n: bootstrap_ratio(sums[n], sums[REFERENCE]) for n in names}
        return cls(trials, counts, sums, changes)

    @property
    def models(self) -> list[str]:
        """The learned predictors among :attr:`sums`."""
        return [n for n in self.sums if n in MODELS]


def summary(totals: Totals, covers: Mapping[str, tuple[np.ndarray, ...]], steps: Sequence[int]) -> list[dict[str, Any]]:
    """One record per predictor and step: pooled error, change and its interval, worst trial, trials won, band.

    ``covers``: predictor -> :func:`~dlfd_lightning.evaluation.out_of_fold.band_cover` of the model's band around
    its poses (empty without a band).
    """
    trials, ref, counts = totals.trials, totals.sums[REFERENCE], totals.counts
    records = []
    for name, sums in totals.sums.items():
        low, high = totals.changes[name]  # (H,) each
        per_trial = sums / ref - 1.0  # (T, H)
        for step in steps:
            h = step - 1
            worst = int(np.argmax(per_trial[:, h]))
            record = {
                "predictor": name,
                "step": step,
                "error_mm": float(sums[:, h].sum() / counts[:, h].sum()),
                "change": float(sums[:, h].sum() / ref[:, h].sum() - 1.0),
                "ci_low": float(low[h] - 1.0),
                "ci_high": float(high[h] - 1.0),
                "worst_change": float(per_trial[worst, h]),
                "worst_trial": int(trials[worst]),
                "won": float(np.mean(per_trial[:, h] < 0)),
            }
            cover = covers.get(name)
            if cover is not None:
                record["cover"] = float(cover[0][h])
                record["cover_lowest"] = float(cover[2][:, h].min())
                record["cover_lowest_trial"] = int(cover[1][int(np.argmin(cover[2][:, h]))])
            records.append(record)
    return records


def images_table(totals: Totals, steps: Sequence[int]) -> list[str]:
    """What the images add, out of fold: the model against its blanked ablation on the same windows, per step.

    The change of the pooled error (negative: the images help), its paired bootstrap interval over trials, and
    the share of trials where the model with images is the better one.
    """
    model, blank = totals.sums["model"], totals.sums["blank"]
    low, high = bootstrap_ratio(model, blank)
    rows = []
    for step in steps:
        h = step - 1
        rows.append([
            str(step), _pct(model[:, h].sum() / blank[:, h].sum() - 1.0),
            f"{_pct(low[h] - 1.0)} .. {_pct(high[h] - 1.0)}", f"{100 * np.mean(model[:, h] < blank[:, h]):.0f}%",
        ])  # fmt: skip
    return markdown_table(["step", "model vs blank", "95% CI (trials)", "trials where the images help"], rows)


def by_trial(totals: Totals, steps: Sequence[int], names: Sequence[str]) -> dict[int, dict[str, list[float]]]:
    """Each trial's mean position error (mm) of ``names`` at ``steps``."""
    columns = [s - 1 for s in steps]
    return {
        int(trial): {n: (totals.sums[n][i, columns] / totals.counts[i, columns]).tolist() for n in names}
        for i, trial in enumerate(totals.trials)
    }


def _pct(value: float) -> str:
    return f"{100 * value:+.1f}%"


def format_summary(records: Sequence[Mapping[str, Any]], steps: Sequence[int]) -> list[str]:
    """The out-of-fold table: one line per step and predictor."""
    header = ["step", "predictor", "error (mm)", "vs last_command", "95% CI (trials)", "worst trial", "trials won",
              "band"]  # fmt: skip
    rows = []
    for step in steps:
        for r in (r for r in records if r["step"] == step):
            worst = f"{_pct(r['worst_change'])} ({r['worst_trial']})"
            if r["worst_change"] > WORST_LIMIT:
                worst = f"**{worst}**"
            band = ""
            if "cover" in r:
                band = f"{r['cover']:.1f}% (lowest {r['cover_lowest']:.1f}%, {r['cover_lowest_trial']})"
            rows.append([
                str(step), r["predictor"], f"{r['error_mm']:.4g}", _pct(r["change"]),
                f"{_pct(r['ci_low'])} .. {_pct(r['ci_high'])}", worst, f"{100 * r['won']:.0f}%", band,
            ])  # fmt: skip
    return markdown_table(header, rows)


def write_report(cv: CrossValidation) -> str:
    """Write ``cv.md``, ``cv.csv`` and the PNGs to the cross-validation's folder; returns the Markdown."""
    collected = collect(cv)
    pred, held = collected.pred, collected.held
    steps = cv_steps(pred.mask.shape[1])
    totals = Totals.of(pred)
    # the band is the model's: around each learnt predictor's poses, does it still cover?
    banded = [n for n in totals.models if not n.startswith("blank")] if pred.std is not None else []
    covers = {n: band_cover(dataclasses.replace(pred, std=collected.stds.get(n, pred.std)), n) for n in banded}
    cover = covers.get("model")
    records = summary(totals, covers, steps)
    models = totals.models
    trials_table = by_trial(totals, steps, [*models, REFERENCE])
    fold_of = {t: k for k, trials in held.items() for t in trials}
    lines = [
        f"# Cross-validation of {cv.source}",
        "",
        describe_folds(cv, held),
        "",
        *format_summary(records, steps),
        "",
        *(["## What the images add", "", *images_table(totals, steps), ""] if "blank" in models else []),
        "## By trial index",
        "",
        f"The trials in order of recording, in blocks of {cv.block}: each block's pooled change against "
        "last_command and its worst trial. A gain that falls with the index is one a user meets on the next "
        "demonstrations.",
        "",
        *drift_table(totals.trials, totals.sums, totals.sums[REFERENCE], steps, cv.block),
        "",
        "![change by trial index](cv_drift.png)",
        "",
        *_folds_section(cv, collected, steps),
        "## Trial by trial",
        "",
        "Each trial's Arm 2 speed (mm per sample) and the lead of the command over the pose (mm), means over "
        "its windows; the last_command error, then each model's change against it (and the band's coverage).",
        "",
        *_trial_lines(trials_table, steps, models, fold_of, describe_trials(pred, cover, steps)),
        "",
        "![change by trial](cv_change_by_trial.png)",
        "![error by horizon](cv_error_by_horizon.png)",
    ]
    text = "\n".join(lines) + "\n"
    write_text(cv.out / "cv.md", text)
    _write_csv(cv.out / "cv.csv", records, trials_table, steps, fold_of)
    _plots(cv, totals, trials_table, steps)
    log.info("cv: out-of-fold figures\n%s", "\n".join(format_summary(records, steps)))
    return text


def _folds_section(cv: CrossValidation, collected: Collected, steps: Sequence[int]) -> list[str]:
    """The report's section on the folds: each fold's trials and the online settings it chose, explained."""
    held, deferrals, gates = collected.held, collected.deferrals, collected.gates
    return [
        "## Folds",
        "",
        *markdown_table(
            [
                "fold",
                "held out",
                "validation",
                "deferral trust/kappa at steps " + ", ".join(map(str, steps)),
                "gate width/warmup",
                "adapted forgetting/prior",
            ],
            [
                [
                    str(k),
                    _ranges(held[k]),
                    _ranges(cv.split(k)["val_trials"]),
                    ", ".join(f"{deferrals[k].trust[s - 1]:.1f}/{deferrals[k].kappa[s - 1]:g}" for s in steps),
                    ", ".join(f"{gates[k].width[s - 1]:g}/{gates[k].warmup[s - 1]}" for s in steps),
                    ", ".join(
                        f"{adapted.forgetting[s - 1]:g}/{adapted.prior[s - 1]:g}"
                        for adapted in [collected.adaptations[k, "adapted"]]
                        for s in steps
                    ),
                ]
                for k in sorted(held)
            ],
        ),
        "",
        "The deferral: share of the correction kept / the band's weight (see dlfd_lightning.evaluation.deferral). "
        "The gate: the span of the trial's error ratio (model over last_command, on the windows whose labels "
        "are known) over which the model is dropped / the known windows before it may act (see "
        "dlfd_lightning.evaluation.online_gate). The adaptation: the forgetting per known window / the prior's "
        "weight in windows (see dlfd_lightning.evaluation.online_adapt).",
        "",
    ]


def describe_folds(cv: CrossValidation, held: Mapping[int, Sequence[int]]) -> str:
    """The report's first paragraph: how the folds were drawn, what validates, what the table shows."""
    alone = f"; folds {', '.join(map(str, sorted(held)))} alone, their held-out trials" if cv.only is not None else ""
    if cv.scheme == "forward":
        folds = (
            f"Forward in time: trials {_ranges(cv.trials)} in order of recording; after the first {cv.first}, "
            f"{cv.folds} blocks of {cv.block}, each fold testing its block and training on the trials recorded "
            f"before it alone{alone}; in every fold the latest {cv.val_trials} of those validate"
        )
    else:
        folds = (
            f"{cv.folds} folds of trials {_ranges(cv.trials)} (seed {cv.seed}{alone}); in every fold "
            f"{cv.val_trials} of its training trials, drawn at random, validate"
        )
    return (
        folds + " (early stopping, the band's calibration, the deferral, the gate, the adaptation), the held-out "
        "trials are scored once. Mean position error of Arm 2's commanded pose, out of fold, every trial scored "
        "by the fold that held it out; the change against last_command on the same labels, its 95% paired "
        "bootstrap interval over trials, the worst trial (bold: more than 5% worse) and the share of trials won."
    )


def describe_trials(
    pred: Predictions, cover: tuple[np.ndarray, ...] | None, steps: Sequence[int]
) -> dict[str, dict[int, str]]:
    """Columns that describe each trial: its speed, its command's lead, the band's ``cover`` at ``steps``."""
    trials, speed, lead = trial_motion(pred)
    columns = {
        "speed": {int(t): f"{v:.3g}" for t, v in zip(trials, speed, strict=True)},
        "lead": {int(t): f"{v:.3g}" for t, v in zip(trials, lead, strict=True)},
    }
    if cover is not None:
        _, cover_trials, per_trial = cover
        for step in steps:
            column = {int(t): f"{c:.0f}%" for t, c in zip(cover_trials, per_trial[:, step - 1], strict=True)}
            columns[f"band h{step}"] = column
    return columns


def _trial_lines(
    table: Mapping[int, Mapping[str, Sequence[float]]],
    steps: Sequence[int],
    models: Sequence[str],
    fold_of: Mapping[int, int],
    columns: Mapping[str, Mapping[int, str]],
) -> list[str]:
    header = ["trial", "fold", *columns, *(f"{REFERENCE} h{s} (mm)" for s in steps)]
    header += [f"{name} h{s}" for name in models for s in steps]
    rows = []
    for trial, values in sorted(table.items()):
        ref = values[REFERENCE]
        cells = [str(trial), str(fold_of[trial]), *(column[trial] for column in columns.values())]
        cells += [f"{v:.4g}" for v in ref]
        cells += [_pct(values[name][i] / ref[i] - 1.0) for name in models for i in range(len(steps))]
        rows.append(cells)
    return markdown_table(header, rows)


def _write_csv(
    path: Path,
    records: Sequence[Mapping[str, Any]],
    table: Mapping[int, Mapping[str, Sequence[float]]],
    steps: Sequence[int],
    fold_of: Mapping[int, int],
) -> None:
    header = ["predictor", "step", "trial", "fold", "error_mm", "change", "ci_low", "ci_high", "worst_change",
              "worst_trial", "won", "cover"]  # fmt: skip
    rows: list[list[Any]] = [
        [r["predictor"], r["step"], "all", "", r["error_mm"], r["change"], r["ci_low"], r["ci_high"],
         r["worst_change"], r["worst_trial"], r["won"], r.get("cover", "")]
        for r in records
    ]  # fmt: skip
    for trial, values in sorted(table.items()):
        for name, errors in values.items():
            for i, step in enumerate(steps):
                change = errors[i] / values[REFERENCE][i] - 1.0
                rows.append([name, step, trial, fold_of[trial], errors[i], change, "", "", "", "", "", ""])
    write_csv(path, header, rows)


def _plots(
    cv: CrossValidation, totals: Totals, table: Mapping[int, Mapping[str, Sequence[float]]], steps: Sequence[int]
) -> None:
    trials = sorted(table)
    per_trial = np.array([np.divide(table[t]["model"], table[t][REFERENCE]) - 1.0 for t in trials])  # (T, S)
    title = f"{cv.source}: each trial out of fold ({cv.folds} {cv.scheme} folds)"
    plot_change_by_trial(trials, 100 * per_trial, steps, cv.out / "cv_change_by_trial.png", title, 100 * WORST_LIMIT)
    curves, intervals, changes = {}, {}, {}
    ref, counts = totals.sums[REFERENCE], totals.counts
    for name, sums in totals.sums.items():
        curves[name] = sums.sum(0) / counts.sum(0)
        if name in totals.changes:
            intervals[name] = bootstrap_ratio(sums, counts)
            low, high = totals.changes[name]
            changes[name] = (100 * (sums.sum(0) / ref.sum(0) - 1), 100 * (low - 1), 100 * (high - 1))
    title = f"{cv.source}: out of fold, 95% interval over trials"
    plot_error_with_interval(curves, intervals, changes, cv.out / "cv_error_by_horizon.png", title)
    shown = [n for n in DRIFT_PREDICTORS if n in totals.sums]
    blocks = trial_blocks(totals.trials.tolist(), cv.block)
    drift = {n: 100 * (totals.sums[n][:, [s - 1 for s in steps]] / ref[:, [s - 1 for s in steps]] - 1) for n in shown}
    pooled = {
        n: 100 * block_changes(totals.trials, totals.sums[n], ref, blocks)[0][:, [s - 1 for s in steps]] for n in shown
    }
    title = f"{cv.source}: the change by trial index ({cv.scheme} folds)"
    plot_drift(totals.trials.tolist(), drift, pooled, blocks, steps, cv.out / "cv_drift.png", title, 100 * WORST_LIMIT)


def _ranges(numbers: Sequence[int]) -> str:
    """``1-5, 8, 10-12``: sorted numbers as runs."""
    values = sorted(int(n) for n in numbers)
    runs: list[str] = []
    start = prev = values[0] if values else 0
    for n in [*values[1:], None]:
        if n is not None and n == prev + 1:
            prev = n
            continue
        runs.append(str(start) if start == prev else f"{start}-{prev}")
        if n is not None:
            start = prev = n
    return ", ".join(runs) if values else ""
