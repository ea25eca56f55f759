"""Callbacks that tests pass to a real ``python -m dlfd_lightning fit`` subprocess (``tests/`` on ``PYTHONPATH``).

``--trainer.callbacks+=probes.FilterSnapshot``: every rank saves its extended Kalman filter state when fit ends,
so a distributed test can compare what each process holds. ``--trainer.callbacks+=probes.KillAt``: the process
sends itself SIGKILL at a chosen training step, as an out-of-memory killer or a pre-empted node would.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any, cast

import lightning.pytorch as pl
import torch
from lightning.pytorch.core.optimizer import LightningOptimizer

from dlfd_lightning.optim.ekf import ExtendedKalmanFilter


class FilterSnapshot(pl.Callback):
    """At the end of fit, write ``<folder>/rank<r>.pt``: the filter's P, its weights and its update count."""

    def __init__(self, folder: str) -> None:
        self.folder = Path(folder)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        ekf = cast(ExtendedKalmanFilter, cast(LightningOptimizer, pl_module.optimizers()).optimizer)
        self.folder.mkdir(parents=True, exist_ok=True)
        snapshot = {
            "P": ekf.dense_covariance(),
            "weights": torch.cat([p.detach().reshape(-1).double() for p in ekf.params]),
            "step": int(ekf.state[ekf.params[0]]["step"]),
        }
        torch.save(snapshot, self.folder / f"rank{trainer.global_rank}.pt")


class KillAt(pl.Callback):
    """SIGKILL this process at the end of training step ``step`` (nothing after it runs, no handler, no flush).

    Lightning calls checkpoint callbacks after all others, so the checkpoint of ``step`` itself is not written.
    """

    def __init__(self, step: int) -> None:
        self.step = step

    def on_train_batch_end(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGKILL)
