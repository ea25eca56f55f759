"""The report of a validation or test stage: printed tables, JSON beside the logs, and the PNGs of its errors."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import lightning.pytorch as pl
from lightning.pytorch.loggers import TensorBoardLogger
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


def log_stage_figures(trainer: pl.Trainer, stage: str, scores: StageScores, reference: str) -> list[str]:
    """Draw the stage's plots and log them as images to every TensorBoard logger, at the trainer's step.

    The error by trial (the model against ``reference``, each trial and reported step) always, the error by
    horizon for H > 1: the figures :func:`report_stage` writes, here at every validation epoch so that
    TensorBoard shows them change as the model trains. Only the process of global rank 0 draws.

    Returns:
        The tags logged (none without a TensorBoard logger).
    """
    from matplotlib import image

    boards = [logger for logger in trainer.loggers if isinstance(logger, TensorBoardLogger)]
    if not boards or not trainer.is_global_zero:
        return []
    title = f"{STAGE_TITLES[stage]} trials"
    by_trial, steps = scores.by_trial.get(stage, {}), reported_steps(scores.horizon)
    logged = []
    with tempfile.TemporaryDirectory() as tmp:
        pictures = {}
        if scores.horizon > 1:
            curves = {name: values["pos_mm"] for name, values in scores.curves[stage].items()}
            pictures["error_by_horizon"] = plot_error_by_horizon(curves, Path(tmp) / "horizon.png", title=title)
        if by_trial:
            path = Path(tmp) / "trial.png"
            pictures["error_by_trial"] = plot_error_by_trial(by_trial, steps, reference, path, f"{title}, one by one")
        for name, path in pictures.items():
            pixels = image.imread(path)[..., :3]  # (H, W, 3) floats in [0, 1], the PNG's alpha dropped
            for board in boards:
                board.experiment.add_image(f"{stage}/{name}", pixels, trainer.global_step, dataformats="HWC")
            logged.append(f"{stage}/{name}")
    return logged
