"""Callbacks shared by every task."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
from lightning.pytorch.callbacks import BasePredictionWriter

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.distributed import gather_objects
from dlfd_lightning.core.files import atomic_path
from dlfd_lightning.evaluation.out_of_fold import Predictions


class PredictionWriter(BasePredictionWriter):
    """Write ``predict`` results to one CSV: one row per window and horizon step.

    Columns: trial, t, step (1: the command of t), the predicted pose, and its std when the task gives one.
    A task with an online rule (:meth:`~dlfd_lightning.tasks.base.PoseTask.online_rule`) has it applied on
    each trial's windows: the poses are the ones the policy would send.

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
        self.applied: str | None = None
        """The online rule the last run applied (None: the model's poses as they are)."""

    def write_on_epoch_end(
        self,
        trainer: pl.Trainer,
        pl_module: pl.LightningModule,
        predictions: Sequence[Any],
        batch_indices: Sequence[Any],
    ) -> None:
        """Gather every batch's windows, apply the task's online rule, write the rows in trial and sample order."""
        # several dataloaders (split.predict names several splits): a list of batches each
        several = bool(predictions) and isinstance(predictions[0], list)
        batches = [batch for loader in predictions for batch in loader] if several else predictions
        keys = batches[0].keys() if batches else ()
        arrays = {key: np.concatenate([np.asarray(out[key].detach().cpu()) for out in batches]) for key in keys}
        # several processes: each predicted its share of the windows (a trial's among them); gathered first, so
        # the online rule sees every window of a trial
        shares = [share for share in gather_objects(arrays) if share]
        arrays = {key: np.concatenate([share[key] for share in shares]) for key in keys} if shares else {}
        has_std = K.PRED_STD in arrays
        online_rule = getattr(pl_module, "online_rule", None)
        rule = online_rule() if callable(online_rule) else None
        if arrays and rule is not None and rule.kind != "none":
            found = Predictions(
                arrays[K.TRIAL], arrays[K.TIME], arrays[K.NEXT_POSE], arrays[K.TARGET_MASK].astype(bool),
                {"model": arrays[K.PRED_POSE], "last_command": arrays[K.LAST_COMMAND]}, arrays.get(K.PRED_STD),
            )  # fmt: skip
            arrays[K.PRED_POSE] = rule.apply(found)
            if has_std:
                arrays[K.PRED_STD] = rule.band_std(found, arrays[K.PRED_POSE])
            self.applied = rule.describe()
        rows: list[list[float | int]] = []
        for i in range(len(arrays.get(K.TRIAL, ()))):
            for h in range(arrays[K.PRED_POSE].shape[1]):  # one row per horizon step: the command of sample t + h
                row: list[float | int] = [int(arrays[K.TRIAL][i]), int(arrays[K.TIME][i]), h + 1]
                row += arrays[K.PRED_POSE][i, h].tolist()
                if has_std:
                    row += arrays[K.PRED_STD][i, h].tolist()
                rows.append(row)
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
