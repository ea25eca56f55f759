"""``python -m dlfd_lightning benchmark``: the paper's two tables under one protocol, with seeds, spread and plots.

A benchmark config (``configs/benchmark/*.yaml``) names one set of rules (the data section every row shares:
the split by trial, image size, window stride, horizon, state; the trainer section: the budget) and the rows:
each a model section of a fit config, with its own data or trainer overrides where it must differ (a
recurrent head's window, a feature model's encoder: ``encoder: ROW``, that row's best checkpoint of the
same seed). Every row is trained and tested with each seed by the same ``fit`` the command line runs (its
``test_after_fit`` tables), in ``<out>/runs/<row>-s<seed>``; then

- ``results.csv``: one line per row, seed and reported horizon step (the paper's MAE, AE, MSE and E>0.01 in
  label z-units, position error mm, rotation error degrees, band coverage where the model gives one, fit and
  inference time, parameters), the three baselines beside them;
- ``results.md``: the paper's two tables (feed-forward, recurrent), mean and spread over the seeds, each
  difference from the best baseline smaller than the spread marked as not significant;
- ``plots/``: error against horizon, predicted against true trajectory of Arm 2 on a test trial with the
  band, its error over the trial's time, and an ensemble's test error against its size.

A finished row (``<out>/rows/<row>-s<seed>.json``) is skipped on a re-run; a killed one resumes from its
newest checkpoint (an ensemble member by member).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np
import yaml

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.files import atomic_path
from dlfd_lightning.datamodules.settings import flatten_settings, group_settings
from dlfd_lightning.evaluation.metrics import METRIC_NAMES, split_step_key, step_key
from dlfd_lightning.training.cli import build_cli

__all__ = ["Benchmark", "BenchmarkRow", "format_results", "load_benchmark", "run_benchmark"]

log = logging.getLogger(__name__)

BASELINE_NAMES: Final = ("last_command", "constant_velocity", "persistence")
TABLES: Final = ("feed-forward", "recurrent")
PROTOCOL_KEYS: Final = (
    "root", "trials", "train_trials", "val_trials", "test_trials", "test_fraction", "val_fraction", "split_seed",
    "image_size", "grayscale", "sample_stride", "views", "sync",
)  # fmt: skip
"""Data settings every row shares (one split by trial, one image size, the same windows): a row may not change them.

Flat names (``split_seed`` for ``split.seed``, see :data:`~dlfd_lightning.datamodules.settings.FLAT_KEYS`)."""


@dataclasses.dataclass(frozen=True)
class BenchmarkRow:
    """One model of the benchmark.

    Attributes:
        name: The row's name in the tables (``F-CNN``, ``GRU``, ...).
        table: ``feed-forward`` or ``recurrent``: the paper's table it belongs to.
        model: The model section of a fit config (``class_path``, ``init_args``).
        data: Overrides of the shared data section for this row (e.g. a recurrent head's ``window``).
        trainer: Overrides of the shared trainer section (e.g. fewer epochs for VGG19).
        encoder: The row whose best checkpoint of the same seed is this row's frozen encoder (feature models).
        blank_images: Serve zero frames: the image ablation of the model.
    """

    name: str
    table: str
    model: Mapping[str, Any]
    data: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    trainer: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    encoder: str | None = None
    blank_images: bool = False

    @property
    def slug(self) -> str:
        """The row's name as a file name."""
        return "".join(c if c.isalnum() else "_" for c in self.name).strip("_").lower()


@dataclasses.dataclass(frozen=True)
class Benchmark:
    """A benchmark config: the shared rules, the seeds and the rows.

    Attributes:
        out: The output folder.
        seeds: Seeds every row runs with.
        data: The data section every row shares.
        trainer: The trainer section every row shares (the budget).
        rows: The rows, in table order; a row's encoder comes before it.
        plot_trial: The test trial of the trajectory plots (None: the first test trial).
    """

    out: str
    seeds: tuple[int, ...]
    data: Mapping[str, Any]
    trainer: Mapping[str, Any]
    rows: tuple[BenchmarkRow, ...]
    plot_trial: int | None = None


def load_benchmark(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Benchmark:
    """Read a benchmark config; ``overrides`` replace its keys (``out``, ``seeds``, ``data.root``, ``trainer.X``).

    The override ``only`` (a list of row names) keeps those rows alone.

    Raises:
        DatasetError: Naming the file and what is wrong with it (an unknown key, a row without a model, an
            encoder row that does not come first, ...).
    """
    path = Path(path)
    try:
        content = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise DatasetError(f"benchmark config {path}: cannot read it ({err})") from err
    if not isinstance(content, dict):
        raise DatasetError(f"benchmark config {path}: not a mapping")
    content = dict(content)
    for section in ("data", "trainer"):
        content[section] = dict(content.get(section) or {})
    for key, value in (overrides or {}).items():
        section, dot, rest = key.partition(".")
        if dot and section in ("data", "trainer"):
            content[section][rest] = value
        else:
            content[key] = value
    content.pop("definitions", None)  # YAML anchors the rows share
    only = content.pop("only", None)  # run these rows alone (an override: --only '[F-CNN, GRU]')
    known = {f.name for f in dataclasses.fields(Benchmark)}
    unknown = sorted(set(content) - known)
    if unknown:
        raise DatasetError(f"benchmark config {path}: unknown key(s) {unknown}; known: {sorted(known)}")
    rows: list[BenchmarkRow] = []
    row_keys = {f.name for f in dataclasses.fields(BenchmarkRow)}
    for i, raw in enumerate(content.get("rows") or []):
        where = f"benchmark config {path}: row {i + 1}"
        if not isinstance(raw, dict) or "name" not in raw or "model" not in raw:
            raise DatasetError(f"{where}: needs a name and a model section")
        bad = sorted(set(raw) - row_keys)
        if bad:
            raise DatasetError(f"{where} ({raw['name']}): unknown key(s) {bad}; known: {sorted(row_keys)}")
        row = BenchmarkRow(**{"table": "feed-forward", **raw})
        changed = sorted(set(flatten_settings(row.data)) & set(PROTOCOL_KEYS))
        if changed:
            raise DatasetError(f"{where} ({row.name}): {changed} are the benchmark's rules, shared by every row")
        if row.table not in TABLES:
            raise DatasetError(f"{where} ({row.name}): table must be one of {list(TABLES)}, got {row.table!r}")
        if row.encoder is not None and row.encoder not in [r.name for r in rows]:
            raise DatasetError(f"{where} ({row.name}): its encoder row {row.encoder!r} must come before it")
        rows.append(row)
    if only is not None:
        missing = sorted(set(only) - {r.name for r in rows})
        if missing:
            raise DatasetError(f"--only: no row(s) {missing} in {path}; it has {[r.name for r in rows]}")
        rows = [r for r in rows if r.name in only]
        needed = sorted({r.encoder for r in rows if r.encoder is not None} - set(only))
        if needed:
            raise DatasetError(f"--only: the rows' encoder row(s) {needed} must run too")
    if not rows:
        raise DatasetError(f"benchmark config {path}: no rows")
    names = [r.name for r in rows]
    if len(set(names)) != len(names):
        raise DatasetError(f"benchmark config {path}: row names must be distinct, got {names}")
    seeds = content.get("seeds") or [0]
    if not all(isinstance(s, int) for s in seeds):
        raise DatasetError(f"benchmark config {path}: seeds must be whole numbers, got {seeds}")
    return Benchmark(
        out=str(content.get("out") or f"outputs/benchmark/{path.stem}"),
        seeds=tuple(seeds),
        data=content["data"],
        trainer=dict(content.get("trainer") or {}),
        rows=tuple(rows),
        plot_trial=content.get("plot_trial"),
    )


def _run_config(bench: Benchmark, row: BenchmarkRow, seed: int, folder: Path, encoder: str | None) -> dict[str, Any]:
    """The fit config of one row and seed: the shared sections, the row's overrides, its encoder, its folder."""
    data = {**flatten_settings(bench.data), **flatten_settings(row.data)}  # flat: one namespace to merge in
    if row.blank_images:
        data["blank_images"] = True
    if encoder is not None:
        data["encoder_ckpt"] = encoder
    trainer = {**bench.trainer, **row.trainer, "default_root_dir": str(folder), "enable_progress_bar": False}
    # the Timer measures the test pass: the inference time per window
    trainer["callbacks"] = [
        *trainer.get("callbacks", []),
        {"class_path": "lightning.pytorch.callbacks.Timer", "init_args": {"interval": "epoch", "verbose": False}},
    ]
    model = dict(row.model)
    if str(model.get("class_path", "")).endswith(".EnsembleTask"):
        # the members' own seeds (resamples, initial weights) follow the run's: seeds 1-100 for seed 0, ...
        model["init_args"] = {**model.get("init_args", {}), "seed": 1 + 100 * seed}
    return {
        "seed_everything": seed,
        "test_after_fit": True,
        "trainer": trainer,
        "model": model,
        "data": group_settings(data, warn=False),
    }


def _newest(folder: Path, name: str) -> Path | None:
    found = sorted(folder.rglob(name), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def _run_row(bench: Benchmark, row: BenchmarkRow, seed: int, out: Path, encoder: str | None) -> dict[str, Any]:
    """Fit and test one row with one seed (resuming a killed run); its figures, checkpoint, times, size."""
    folder = out / "runs" / f"{row.slug}-s{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    config = folder / "config.yaml"
    config.write_text(yaml.safe_dump(_run_config(bench, row, seed, folder, encoder), sort_keys=False))
    args = ["fit", "--config", str(config)]
    last = _newest(folder, "last.ckpt")
    is_ensemble = str(row.model.get("class_path", "")).endswith(".EnsembleTask")
    if last is not None and not is_ensemble:  # killed mid-row: go on from its newest epoch
        log.info("benchmark: %s seed %d resumes from %s", row.name, seed, last)
        args += ["--ckpt_path", str(last)]
    tic = time.perf_counter()
    cli = build_cli(args)
    wall = time.perf_counter() - tic
    log_dir = Path(cli.trainer.log_dir or folder)
    callback = cli.trainer.checkpoint_callback
    best = _scored(cli._fitted_checkpoint or (getattr(callback, "best_model_path", "") if callback else ""))
    tables = {stage: json.loads((log_dir / f"{stage}_metrics.json").read_text()) for stage in ("val", "test")}
    by_step = log_dir / "test_metrics_by_step.json"
    test_windows = len(cli.datamodule.datasets["test"])
    test_s = _stage_seconds(cli.trainer)
    return {
        "name": row.name,
        "table": row.table,
        "seed": seed,
        "checkpoint": str(best),
        "log_dir": str(log_dir),
        "fit_s": wall,
        "infer_ms": 1000.0 * test_s / max(test_windows, 1) if test_s else float("nan"),
        "params": sum(p.numel() for p in cli.model.parameters()),
        "val": tables["val"],
        "test": tables["test"],
        "test_by_step": json.loads(by_step.read_text()) if by_step.is_file() else None,
    }


def _scored(checkpoint: str) -> str:
    """The checkpoint the tables scored: the calibrated copy ``test_after_fit`` writes for a model with a band."""
    if not checkpoint:
        return checkpoint
    calibrated = Path(checkpoint).with_name(f"{Path(checkpoint).stem}-calibrated.ckpt")
    return str(calibrated) if calibrated.is_file() else checkpoint


def _stage_seconds(trainer: Any) -> float:
    """Seconds of the trainer's last test run (its Timer callback), 0 without one."""
    from lightning.pytorch.callbacks import Timer

    for callback in trainer.callbacks:
        if isinstance(callback, Timer):
            return float(callback.time_elapsed("test"))
    return 0.0


def run_benchmark(bench: Benchmark) -> list[dict[str, Any]]:
    """Run every row and seed not yet finished, then write the CSV, the tables and the plots; returns the runs.

    Raises:
        DatasetError: If the output folder holds runs of another benchmark config.
    """
    out = Path(bench.out)
    (out / "rows").mkdir(parents=True, exist_ok=True)
    _claim(out, bench)
    runs: list[dict[str, Any]] = []
    total = len(bench.rows) * len(bench.seeds)
    for row in bench.rows:
        for seed in bench.seeds:
            done = out / "rows" / f"{row.slug}-s{seed}.json"
            if done.is_file():
                log.info("benchmark: %s seed %d done in an earlier run, kept", row.name, seed)
                runs.append(json.loads(done.read_text()))
                continue
            encoder = None
            if row.encoder is not None:
                source = next(r for r in runs if r["name"] == row.encoder and r["seed"] == seed)
                encoder = source["checkpoint"]
            log.info("benchmark: [%d/%d] %s seed %d", len(runs) + 1, total, row.name, seed)
            run = _run_row(bench, row, seed, out, encoder)
            with atomic_path(done) as tmp:
                tmp.write_text(json.dumps(run, indent=1))
            runs.append(run)
    write_outputs(bench, runs, out)
    return runs


def _claim(out: Path, bench: Benchmark) -> None:
    """Record the rules in ``out``, or refuse a folder whose finished rows followed other rules."""
    rules = json.loads(json.dumps({"data": flatten_settings(bench.data), "trainer": bench.trainer}, default=str))
    path = out / "benchmark.json"
    if path.is_file() and json.loads(path.read_text()) != rules:
        raise DatasetError(f"{out} holds a benchmark run under other rules (see {path}); give another out or delete it")
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(rules, indent=1))


# Outputs -------------------------------------------------------------------------------------------------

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
        lines = [f"**{table} models**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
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
            lines.append("| " + " | ".join(cells) + " |")
        for name in BASELINE_NAMES:
            values = baselines[name]
            cells = [name, *(f"{values[m]:.4g}" for m in ("MAE", "AE", "MSE", "E>0.01"))]
            cells += [f"{values[step_key('pos_mm', s)]:.4g}" for s in steps]
            cells += ["-", "-", "0", "-"]
            lines.append("| " + " | ".join(cells) + " |")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def write_outputs(bench: Benchmark, runs: Sequence[dict[str, Any]], out: Path) -> None:
    """``results.csv``, ``results.md`` and ``plots/`` of the finished runs."""
    if not runs:
        return
    lines = results_rows(runs)
    with atomic_path(out / "results.csv") as tmp, tmp.open("w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(lines[0]))
        writer.writeheader()
        writer.writerows(lines)
    steps = sorted({split_step_key(k)[1] for k in runs[0]["test"]["model"]})
    table = format_results(runs, steps)
    with atomic_path(out / "results.md") as tmp:
        tmp.write_text(table + "\n")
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
    from dlfd_lightning.data.reader import read_trial
    from dlfd_lightning.evaluation.plots import plot_trajectory

    slug = next(row.slug for row in bench.rows if row.name == run["name"])
    config = folder.parent / "runs" / f"{slug}-s{run['seed']}" / "config.yaml"  # written by _run_row
    predictions = folder.parent / "runs" / f"predict-{slug}-s{run['seed']}"
    if _newest(predictions, "predictions.csv") is None:
        args = ["predict", "--config", str(config), "--ckpt_path", _scored(run["checkpoint"]),
                "--trainer.default_root_dir", str(predictions)]  # fmt: skip
        build_cli(args)
    written = _newest(predictions, "predictions.csv")
    if written is None:
        raise DatasetError(f"benchmark: predict of {run['name']} seed {run['seed']} wrote no predictions.csv")
    with written.open() as file:  # the test trials, as the predictions hold them
        trials = sorted({int(line["trial"]) for line in csv.DictReader(file)})
    number = bench.plot_trial if bench.plot_trial is not None else trials[0]
    root = flatten_settings(yaml.safe_load(config.read_text())["data"])["root"]
    trial = read_trial(root, number, ())
    plot_trajectory(written, trial, number, folder / f"trajectory_{slug}_trial{number}.png", title=run["name"])
