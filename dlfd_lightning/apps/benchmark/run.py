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

import logging
from pathlib import Path
from typing import Any

from dlfd_lightning.apps.benchmark.config import Benchmark, BenchmarkRow, load_benchmark
from dlfd_lightning.apps.benchmark.report import BASELINE_NAMES, format_results, write_outputs
from dlfd_lightning.apps.runs import claim, fit_run, read_row, write_row
from dlfd_lightning.datamodules.settings import flatten_settings, group_settings

__all__ = ["BASELINE_NAMES", "Benchmark", "BenchmarkRow", "format_results", "load_benchmark", "run_benchmark"]

log = logging.getLogger(__name__)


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
        "data": group_settings(data, strict=False),
    }


def _run_row(bench: Benchmark, row: BenchmarkRow, seed: int, out: Path, encoder: str | None) -> dict[str, Any]:
    """Fit and test one row with one seed (resuming a killed run); its figures, checkpoint, times, size."""
    folder = out / "runs" / f"{row.slug}-s{seed}"
    run = fit_run(_run_config(bench, row, seed, folder, encoder), folder, f"benchmark: {row.name} seed {seed}")
    return {"name": row.name, "table": row.table, "seed": seed, **run}


def run_benchmark(bench: Benchmark) -> list[dict[str, Any]]:
    """Run every row and seed not yet finished, then write the CSV, the tables and the plots; returns the runs.

    Raises:
        DatasetError: If the output folder holds runs of another benchmark config.
    """
    out = Path(bench.out)
    (out / "rows").mkdir(parents=True, exist_ok=True)
    claim(out, "benchmark.json", {"data": flatten_settings(bench.data), "trainer": bench.trainer}, "a benchmark run")
    runs: list[dict[str, Any]] = []
    total = len(bench.rows) * len(bench.seeds)
    for row in bench.rows:
        for seed in bench.seeds:
            key = f"{row.slug}-s{seed}"
            done = read_row(out, key)
            if done is not None:
                log.info("benchmark: %s seed %d done in an earlier run, kept", row.name, seed)
                runs.append(done)
                continue
            encoder = None
            if row.encoder is not None:
                source = next(r for r in runs if r["name"] == row.encoder and r["seed"] == seed)
                encoder = source["checkpoint"]
            log.info("benchmark: [%d/%d] %s seed %d", len(runs) + 1, total, row.name, seed)
            run = _run_row(bench, row, seed, out, encoder)
            write_row(out, key, run)
            runs.append(run)
    write_outputs(bench, runs, out)
    return runs
