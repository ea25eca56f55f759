"""The report of a validation or test stage: printed tables, JSON beside the logs, and the PNGs of its errors."""

from __future__ import annotations

import json
from pathlib import Path

from lightning.pytorch.utilities import rank_zero_info

from dlfd_lightning.evaluation.metrics import reported_steps
from dlfd_lightning.evaluation.plots import plot_error_by_horizon, plot_error_by_trial
from dlfd_lightning.evaluation.tables import format_table, format_trial_table
from dlfd_lightning.tasks.scoring import StageScores

STAGE_TITLES = {"val": "validation", "test": "test"}
"""Title of the printed table of each stage."""


def report_stage(
    table: dict[str, dict[str, float]], stage: str, scores: StageScores, reference: str, folder: Path | None
) -> None:
    """Print ``table`` and each trial's errors; write them to ``folder`` (None: print only).

    Writes ``<stage>_metrics.json``; for H > 1 also every step's metrics (``<stage>_metrics_by_step.json``)
    and the error-by-horizon PNG; for every H each trial's position error, the model's beside the baselines'
    (``<stage>_metrics_by_trial.json``, and ``<stage>_error_by_trial.png`` against ``reference``).
    """
    title = f"{STAGE_TITLES[stage]} trials"
    rank_zero_info(format_table(table, title=title))
    by_trial, steps = scores.by_trial.get(stage, {}), reported_steps(scores.horizon)
    if by_trial:
        rank_zero_info(format_trial_table(by_trial, steps, reference, title))
    if folder is None:  # a run without a logger has no log folder, and the table is not strewn in the cwd
        return
    (folder / f"{stage}_metrics.json").write_text(json.dumps(table, indent=2))
    if scores.horizon > 1:
        # every step of every metric, for `python -m dlfd_lightning plot` to draw beside other runs
        (folder / f"{stage}_metrics_by_step.json").write_text(json.dumps(scores.curves[stage], indent=2))
        curves = {name: values["pos_mm"] for name, values in scores.curves[stage].items()}
        plot_error_by_horizon(curves, folder / f"{stage}_error_by_horizon.png", title=title)
    if by_trial:
        (folder / f"{stage}_metrics_by_trial.json").write_text(json.dumps(by_trial, indent=2))
        plot_error_by_trial(by_trial, steps, reference, folder / f"{stage}_error_by_trial.png", f"{title}, one by one")
