"""The benchmark's outputs: ``results.csv``, the paper's two tables in ``results.md`` and ``plots/``."""

from __future__ import annotations

import csv
import logging
import math
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np
import yaml

from dlfd_lightning.apps.benchmark.config import TABLES, Benchmark
from dlfd_lightning.apps.runs import markdown_table, newest, scored_checkpoint, write_csv, write_text
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.evaluation.metrics import METRIC_NAMES, split_step_key, step_key
from dlfd_lightning.training.cli import build_cli

log = logging.getLogger("dlfd_lightning.apps.benchmark.run")  # the benchmark's one logger

BASELINE_NAMES: Final = ("last_command", "constant_velocity", "persistence")
"""The baselines every table lists below its rows."""


CSV_METRICS: Final = (*METRIC_NAMES, "cover95_cal", "width_mm_cal")


def results_rows(runs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The CSV's lines: one per run and reported horizon step, the baselines (of the first run) after the first.

    Every row is scored on the same windows (the protocol), so the baselines are listed once.
    """
    lines: list[dict[str, Any]] = []
    for i, run in enumerate(runs):
        lines += _lines(run["name"], run["test"]["model"], run, own=True)
        if i == 0:
            for name in BASELINE_NAMES:
                lines += _lines(name, run["test"][name], run, own=False)
    return lines


def _lines(predictor: str, values: Mapping[str, float], run: Mapping[str, Any], own: bool) -> list[dict[str, Any]]:
    """``predictor``'s lines of ``run``, one per step; the run's time and size on its own model's lines only."""
    lines = []
    for step in sorted({split_step_key(k)[1] for k in values}):
        line: dict[str, Any] = {"model": predictor, "table": run["table"], "seed": run["seed"], "step": step}
        line.update({m: values.get(step_key(m, step), "") for m in CSV_METRICS})
        line.update({k: run[k] if own else "" for k in ("fit_s", "infer_ms", "params")})
        lines.append(line)
    return lines


def _mean_std(values: Sequence[float | None]) -> tuple[float, float]:
    """Mean and sample standard deviation of the finite values (nan, nan without any)."""
    array = np.asarray([v for v in values if isinstance(v, float) and math.isfinite(v)], dtype=float)
    if array.size == 0:
        return float("nan"), float("nan")
    return float(array.mean()), float(array.std(ddof=1)) if array.size > 1 else 0.0


def format_results(runs: Sequence[Mapping[str, Any]], steps: Sequence[int]) -> str:
    """The paper's two tables as Markdown: per row mean ± spread over seeds, the baselines below each.

    Columns: the paper's MAE, AE, Loss (MSE) and E>0.01 (%) at step 1, position error (mm) at each step of
    ``steps``, the calibrated band's coverage where a row has one, fit time and parameters. A position error
    whose difference from the best baseline is smaller than the row's spread over seeds is marked ``(n.s.)``.
    """
    baselines = runs[0]["test"]
    best = {s: min(baselines[b][step_key("pos_mm", s)] for b in BASELINE_NAMES) for s in steps}
    pos = [f"pos mm @{s}" for s in steps]
    header = ["model", "MAE", "AE", "Loss (MSE)", "E>0.01 %", *pos, "band cover %", "fit s", "params", "seeds"]
    blocks = []
    for table in TABLES:
        names = list(dict.fromkeys(r["name"] for r in runs if r["table"] == table))
        if not names:
            continue
        rows = []
        for name in names:
            mine = [r for r in runs if r["name"] == name]
            cells = [name]
            for metric in ("MAE", "AE", "MSE", "E>0.01"):
                mean, std = _mean_std([r["test"]["model"][metric] for r in mine])
                cells.append(f"{mean:.4g} ± {std:.2g}")
            for s in steps:  # a row of a shorter horizon (KF-RMLP's 1) has no later steps
                mean, std = _mean_std([r["test"]["model"].get(step_key("pos_mm", s)) for r in mine])
                if not math.isfinite(mean):
                    cells.append("-")
                    continue
                mark = " (n.s.)" if len(mine) > 1 and abs(mean - best[s]) < std else ""
                cells.append(f"{mean:.4g} ± {std:.2g}{mark}")
            cover = [r["test"]["model"].get("cover95_cal") for r in mine]
            mean, std = _mean_std([c for c in cover if c is not None])
            cells.append(f"{mean:.1f} ± {std:.1f}" if math.isfinite(mean) else "-")
            cells.append(f"{_mean_std([r['fit_s'] for r in mine])[0]:.0f}")
            cells.append(f"{mine[0]['params']:,}")
            cells.append(str(len(mine)))
            rows.append(cells)
        for name in BASELINE_NAMES:
            values = baselines[name]
            cells = [name, *(f"{values[m]:.4g}" for m in ("MAE", "AE", "MSE", "E>0.01"))]
            cells += [f"{values[step_key('pos_mm', s)]:.4g}" for s in steps]
            cells += ["-", "-", "0", "-"]
            rows.append(cells)
        blocks.append("\n".join([f"**{table} models**", "", *markdown_table(header, rows)]))
    return "\n\n".join(blocks)


def write_outputs(bench: Benchmark, runs: Sequence[dict[str, Any]], out: Path) -> None:
    """``results.csv``, ``results.md`` and ``plots/`` of the finished runs."""
    if not runs:
        return
    lines = results_rows(runs)
    header = list(lines[0])
    write_csv(out / "results.csv", header, ([line[k] for k in header] for line in lines))
    steps = sorted({split_step_key(k)[1] for k in runs[0]["test"]["model"]})
    table = format_results(runs, steps)
    write_text(out / "results.md", table + "\n")
    _plots(bench, runs, out / "plots")
    log.info("benchmark tables (test trials):\n%s\nwrote %s", table, out)


def _plots(bench: Benchmark, runs: Sequence[Mapping[str, Any]], folder: Path) -> None:
    """Error against horizon; the best row's trajectory and error over time on a test trial; ensemble sizes."""
    from dlfd_lightning.evaluation.plots import plot_error_by_horizon

    folder.mkdir(parents=True, exist_ok=True)
    curves: dict[str, list[float]] = {}
    for name in dict.fromkeys(r["name"] for r in runs):
        steps = [r["test_by_step"]["model"]["pos_mm"] for r in runs if r["name"] == name and r["test_by_step"]]
        if steps:
            curves[name] = list(np.mean(np.asarray(steps), axis=0))
    first = runs[0]["test_by_step"]
    if curves and first:
        for name in BASELINE_NAMES:
            curves[name] = list(first[name]["pos_mm"])
        import matplotlib

        tab20 = matplotlib.colormaps["tab20"]
        palette = [tab20(i) for i in range(20)]  # a colour for each of up to 20 rows (an int indexes its table)
        rows = [n for n in curves if n not in BASELINE_NAMES]
        styles = {n: {"linewidth": 1.4, "color": palette[i % len(palette)]} for i, n in enumerate(rows)}
        plot_error_by_horizon(curves, folder / "error_by_horizon.png", title="test trials", styles=styles)
        # the rows lie within a few percent of each other: drawn against last_command, the differences show
        bar = np.asarray(first["last_command"]["pos_mm"])
        relative = {n: list(np.asarray(v) / bar) for n, v in curves.items() if n in (*rows, "last_command")}
        plot_error_by_horizon(
            relative, folder / "error_by_horizon_relative.png", title="test trials, against last_command",
            ylabel="mean position error / last_command's", styles=styles, log_scale=False,
        )  # fmt: skip
    for run in runs:  # an ensemble's test error against its size (its own plot, seed by seed)
        sized = Path(run["log_dir"]) / "test_error_by_size.png"
        if sized.is_file():
            shutil.copyfile(sized, folder / f"{run['name']}_s{run['seed']}_error_by_size.png".replace(" ", "_"))
    _trajectory_plots(bench, runs, folder)


def _trajectory_plots(bench: Benchmark, runs: Sequence[Mapping[str, Any]], folder: Path) -> None:
    """Plot one test trial as predicted by the best row, and by the best row with a band if that is another.

    "Best" is the lowest mean validation error over the seeds (the test trials choose nothing); the blanked
    ablation is not a candidate.
    """
    models = [r for r in runs if not any(r["name"] == row.name and row.blank_images for row in bench.rows)]
    by_name: dict[str, list[float]] = {}
    for r in models:
        by_name.setdefault(r["name"], []).append(r["val"]["model"]["pos_mm"])
    ranked = sorted(by_name, key=lambda n: float(np.mean(by_name[n])))
    banded = [n for n in ranked if any(r["name"] == n and "cover95_cal" in r["test"]["model"] for r in models)]
    for name in dict.fromkeys([ranked[0], *banded[:1]]):
        _trajectory_plot(bench, next(r for r in models if r["name"] == name), folder)


def _trajectory_plot(bench: Benchmark, run: Mapping[str, Any], folder: Path) -> None:
    """Predict the test trials with ``run``'s checkpoint and plot one trial: ``trajectory_<row>_trial<n>.png``.

    The predictions of an earlier call are reused: a re-run of a finished benchmark predicts nothing again.
    """
    from dlfd_lightning.datamodules.settings import configured_source
    from dlfd_lightning.evaluation.plots import plot_trajectory

    slug = next(row.slug for row in bench.rows if row.name == run["name"])
    config = folder.parent / "runs" / f"{slug}-s{run['seed']}" / "config.yaml"  # written by _run_row
    predictions = folder.parent / "runs" / f"predict-{slug}-s{run['seed']}"
    if newest(predictions, "predictions.csv") is None:
        args = ["predict", "--config", str(config), "--ckpt_path", scored_checkpoint(run["checkpoint"]),
                "--trainer.default_root_dir", str(predictions)]  # fmt: skip
        build_cli(args)
    written = newest(predictions, "predictions.csv")
    if written is None:
        raise DatasetError(f"benchmark: predict of {run['name']} seed {run['seed']} wrote no predictions.csv")
    with written.open() as file:  # the test trials, as the predictions hold them
        trials = sorted({int(line["trial"]) for line in csv.DictReader(file)})
    number = bench.plot_trial if bench.plot_trial is not None else trials[0]
    trial = configured_source(yaml.safe_load(config.read_text())["data"]).read(number)
    plot_trajectory(written, trial, number, folder / f"trajectory_{slug}_trial{number}.png", title=run["name"])
