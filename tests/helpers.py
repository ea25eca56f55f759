"""Helpers shared by the tests that drive the real command line on tiny data."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from lightning.pytorch import LightningModule

from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.datamodules.settings import group_settings
from dlfd_lightning.io.format import CHECKPOINT_FORMAT, FORMAT_KEY

REPO = Path(__file__).resolve().parents[1]
QUICKSTART = str(REPO / "configs" / "quickstart.yaml")
# trainer arguments of a fit that only has to run: one epoch of two training and one validation batch
ONE_SHORT_EPOCH = (
    "--trainer.max_epochs",
    "1",
    "--trainer.limit_train_batches",
    "2",
    "--trainer.limit_val_batches",
    "1",
)


def make_datamodule(**settings: object) -> DLfDDataModule:
    """A DLfDDataModule of settings by their flat names, for brevity (``window=3`` sets ``windows.window``)."""
    return DLfDDataModule.from_config(group_settings(settings, strict=False))


def cli_args(sub: str, config: str, root: Path, work: Path, out: str, *extra: str) -> list[str]:
    """Arguments of ``main`` for ``sub`` with ``config`` on the tiny data at ``root``, writing under ``work``."""
    return [
        sub,
        "--config",
        config,
        "--data.source.root",
        str(root),
        "--data.loader.cache_dir",
        str(work / "cache"),
        "--data.loader.cache_workers",
        "0",
        "--data.frames.image_size",
        "[24, 32]",
        "--data.loader.batch_size",
        "8",
        "--data.split.trials",
        "null",  # real-data configs pin trials 1-50; the tiny data has six
        "--trainer.default_root_dir",
        str(work / out),
        "--trainer.enable_progress_bar",
        "false",
        *extra,
    ]


def save_task_checkpoint(task: LightningModule, path: Path) -> Path:
    """The parts of a Lightning checkpoint that this package reads: weights, hyperparameters, format."""
    torch.save(
        {"state_dict": task.state_dict(), "hyper_parameters": dict(task.hparams), FORMAT_KEY: CHECKPOINT_FORMAT}, path
    )
    return path


def read_video(path: Path) -> list[np.ndarray]:
    """Every frame of a video as OpenCV decodes it: (H0, W0, 3) BGR uint8, in order."""
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return frames


def run_cli(args: list[str], returncode: int = 0) -> subprocess.CompletedProcess[str]:
    """``python -m dlfd_lightning ARGS`` in a fresh process, ``tests/`` importable (for its probe callbacks).

    Fails the test with the tail of its stderr unless it exits with ``returncode`` (negative: killed by
    that signal). It runs in a process group of its own, so a timeout also stops the ranks it launched.
    """
    tests = str(Path(__file__).resolve().parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (tests, os.environ.get("PYTHONPATH")) if p)}
    command = [sys.executable, "-m", "dlfd_lightning", *args]
    with subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          start_new_session=True) as process:  # fmt: skip
        try:
            stdout, stderr = process.communicate(timeout=600)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.communicate()
            pytest.fail(f"python -m dlfd_lightning {args[0]} ran past 600 s")
    if process.returncode != returncode:
        pytest.fail(f"python -m dlfd_lightning {args[0]} exited {process.returncode}:\n{stderr[-3000:]}")
    return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)


def only(folder: Path, pattern: str) -> Path:
    """The one file matching ``pattern`` anywhere under ``folder`` (fails the test if there is not exactly one)."""
    found = sorted(folder.rglob(pattern))
    assert len(found) == 1, f"expected one {pattern} under {folder}, found {found}"
    return found[0]
