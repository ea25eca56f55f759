"""The report of a validation or test stage: printed tables, JSON beside the logs, and the PNGs of its errors."""

from __future__ import annotations

import json
import tempfile
from collections.abc import Mapping
from pathlib import Path

import lightning.pytorch as pl
from lightning.pytorch.loggers import TensorBoardLogger

from dlfd_lightning.core.results import report_result
from dlfd_lightning.evaluation.metrics import reported_steps
from dlfd_lightning.evaluation.plots import plot_error_by_horizon, plot_error_by_trial
from dlfd_lightning.evaluation.tables import format_table, format_trial_table
from dlfd_lightning.tasks.scoring import StageScores

STAGE_TITLES = {"val": "validation", "test": "test"}
"""Title of the printed table of each stage."""


def draw_stage_figures(stage: str, scores: StageScores, reference: str, folder: Path) -> dict[str, Path]:
    """The stage's plots as PNGs in ``folder``, by name.

    ``error_by_trial`` (the model against ``reference``, each trial and reported step) always, and
    ``error_by_horizon`` for H > 1; written as ``<stage>_<name>.png``.
    """
    title = f"{STAGE_TITLES[stage]} trials"
    by_trial, steps = scores.by_trial.get(stage, {}), reported_steps(scores.horizon)
    figures = {}
    if scores.horizon > 1:
        curves = {name: values["pos_mm"] for name, values in scores.curves[stage].items()}
        path = folder / f"{stage}_error_by_horizon.png"
        figures["error_by_horizon"] = plot_error_by_horizon(curves, path, title=title)
    if by_trial:
        path = folder / f"{stage}_error_by_trial.png"
        figures["error_by_trial"] = plot_error_by_trial(by_trial, steps, reference, path, f"{title}, one by one")
    return figures


def report_stage(
    table: dict[str, dict[str, float]], stage: str, scores: StageScores, reference: str, folder: Path | None
) -> dict[str, Path]:
    """Print ``table`` and each trial's errors; write them to ``folder`` (None: print only).

    Writes ``<stage>_metrics.json``; for H > 1 also every step's metrics (``<stage>_metrics_by_step.json``)
    and the error-by-horizon PNG; for every H each trial's position error, the model's beside the baselines'
    (``<stage>_metrics_by_trial.json``, and ``<stage>_error_by_trial.png`` against ``reference``).

    Returns:
        The figures written, by name (see :func:`draw_stage_figures`); none without a folder.
    """
    title = f"{STAGE_TITLES[stage]} trials"
    report_result(format_table(table, title=title))
    by_trial, steps = scores.by_trial.get(stage, {}), reported_steps(scores.horizon)
    if by_trial:
        report_result(format_trial_table(by_trial, steps, reference, title))
    if folder is None:  # a run without a logger has no log folder, and the table is not strewn in the cwd
        return {}
    (folder / f"{stage}_metrics.json").write_text(json.dumps(table, indent=2))
    if scores.horizon > 1:
        # every step of every metric, for `python -m dlfd_lightning plot` to draw beside other runs
        (folder / f"{stage}_metrics_by_step.json").write_text(json.dumps(scores.curves[stage], indent=2))
    if by_trial:
        (folder / f"{stage}_metrics_by_trial.json").write_text(json.dumps(by_trial, indent=2))
    return draw_stage_figures(stage, scores, reference, folder)


def log_stage_figures(
    trainer: pl.Trainer, stage: str, scores: StageScores, reference: str, drawn: Mapping[str, Path] | None = None
) -> list[str]:
    """Log the stage's plots as images to every TensorBoard logger, at the trainer's step.

    The figures of :func:`draw_stage_figures`, here at every validation epoch so that TensorBoard shows them
    change as the model trains: ``drawn`` where :func:`report_stage` has just written them, else drawn into a
    temporary folder. Only the process of global rank 0 logs.

    Returns:
        The tags logged (none without a TensorBoard logger).
    """
    from matplotlib import image

    boards = [logger for logger in trainer.loggers if isinstance(logger, TensorBoardLogger)]
    if not boards or not trainer.is_global_zero:
        return []
    with tempfile.TemporaryDirectory() as tmp:
        figures = drawn if drawn is not None else draw_stage_figures(stage, scores, reference, Path(tmp))
        for name, path in figures.items():
            pixels = image.imread(path)[..., :3]  # (H, W, 3) floats in [0, 1], the PNG's alpha dropped
            for board in boards:
                board.experiment.add_image(f"{stage}/{name}", pixels, trainer.global_step, dataformats="HWC")
    return [f"{stage}/{name}" for name in figures]
