"""Pieces the benchmark scripts share (run them as ``python benchmarks/<name>.py``)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import lightning.pytorch as pl

from dlfd_lightning.data.synthetic.dataset import write_synthetic_dataset

DEFAULT_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "d-lfd"


def parse_trials(text: str) -> list[int]:
    """'1-6' or '1,4,7' or '3'."""
    trials: list[int] = []
    for part in text.split(","):
        first, _, last = part.partition("-")
        trials.extend(range(int(first), int(last or first) + 1))
    return trials


def add_window_arguments(parser: argparse.ArgumentParser, window: int) -> None:
    """The data and encoder options of the benchmarks that train on windows of d-lfd trials."""
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="d-lfd root (default: %(default)s)")
    parser.add_argument("--trials", type=parse_trials, default=list(range(1, 7)), help="e.g. 1-6 or 1,5,9")
    parser.add_argument("--views", nargs="+", default=["p1_left", "p2_left"])
    parser.add_argument("--size", type=int, nargs=2, default=[61, 78], metavar=("H", "W"))
    parser.add_argument("--widths", type=int, nargs="+", default=[16, 32, 64, 128], help="F-CNN block widths")
    parser.add_argument("--window", type=int, default=window)
    parser.add_argument("--batch", type=int, default=32)


def dataset_root(root: Path, trials: list[int], views: list[str], tmp: Path) -> Path:
    """``root`` when it holds a d-lfd layout, else a small synthetic dataset written under ``tmp``."""
    if (root / "Data").is_dir():
        return root
    print(f"no d-lfd data at {root}: writing {max(trials)} synthetic trials to a temporary folder")
    return write_synthetic_dataset(tmp / "synthetic", trials=max(trials), seed=0, views=views, samples=(60, 90))


class EpochTimer(pl.Callback):
    """Wall time of every training epoch, from its first batch to its end."""

    def __init__(self) -> None:
        self.seconds: list[float] = []
        self._start = 0.0

    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._start = time.perf_counter()

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.seconds.append(time.perf_counter() - self._start)


def bare_trainer(epochs: int, timer: EpochTimer) -> pl.Trainer:
    """A CPU Trainer with logging, checkpoints, progress bars and validation off: only the training loop runs."""
    return pl.Trainer(
        max_epochs=epochs,
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        limit_val_batches=0,
        callbacks=[timer],
    )
