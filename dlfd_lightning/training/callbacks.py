"""Callbacks shared by every task."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import BasePredictionWriter

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.distributed import gather_objects
from dlfd_lightning.core.files import atomic_path


class PredictionWriter(BasePredictionWriter):
    """Write ``predict`` results to one CSV: one row per window and horizon step.

    Columns: trial, t, step (1: the command of t), the predicted pose, and its std when the task gives one.

    ``python -m dlfd_lightning predict`` adds one unless the config has one (to write elsewhere:
    ``--trainer.callbacks+=dlfd_lightning.training.callbacks.PredictionWriter --trainer.callbacks.path FILE``).
    The file is written under a temporary name and renamed, so an interrupted run leaves no half table.

    Args:
        path: the CSV to write (default ``<log dir>/predictions.csv``).
    """

    def __init__(self, path: str | None = None) -> None:
        super().__init__(write_interval="epoch")
        self.path = path
        self.written: Path | None = None
        """The CSV written by the last predict run (None before)."""

    def write_on_epoch_end(
        self,
        trainer: pl.Trainer,
        pl_module: pl.LightningModule,
        predictions: Sequence[Any],
        batch_indices: Sequence[Any],
    ) -> None:
        """Gather every batch's rows and write them in trial and sample order."""
        batches = predictions[0] if predictions and isinstance(predictions[0], list) else predictions
        rows: list[list[float | int]] = []
        has_std = bool(batches) and K.PRED_STD in batches[0]
        for out in batches:
            poses = out[K.PRED_POSE]  # (B, H, 7)
            for i in range(len(out[K.TRIAL])):
                for h in range(poses.shape[1]):  # one row per horizon step: the command of sample t + h
                    row: list[float | int] = [int(out[K.TRIAL][i]), int(out[K.TIME][i]), h + 1, *poses[i, h].tolist()]
                    if has_std:
                        row += out[K.PRED_STD][i, h].tolist()
                    rows.append(row)
        # several processes: each predicted its share of the windows; the global-zero one writes them all
        rows = [row for share in gather_objects(rows) for row in share]
        rows.sort(key=lambda r: (r[0], r[1], r[2]))
        header = [K.TRIAL, K.TIME, "step", *K.POSE_NAMES] + ([f"std_{n}" for n in K.POSE_NAMES] if has_std else [])
        log_dir = trainer.log_dir  # a collective under DDP: asked on every rank
        if not trainer.is_global_zero:
            return
        target = Path(self.path or Path(log_dir or ".") / "predictions.csv")
        target.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(target) as tmp, tmp.open("w", newline="") as file:
            writer = csv.writer(file)
            writer.writerow(header)
            writer.writerows(rows)
        self.written = target
