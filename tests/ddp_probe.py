"""A callback for the distributed tests: every rank saves its extended Kalman filter state when fit ends.

Passed to a real ``python -m dlfd_lightning fit`` subprocess with ``--trainer.callbacks+=ddp_probe.FilterSnapshot``
(``tests/`` on ``PYTHONPATH``), so the test can compare what each process holds.
"""

from __future__ import annotations

from pathlib import Path
from typing import cast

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
