"""What one process of a multi-process run may and must do alone: the collectives every rank has to join.

Lightning's ``trainer.log_dir`` broadcasts the folder from rank 0, so every rank must ask for it the same
number of times; a rank-0-only ``if`` around it hangs the run. Files are written by the global-zero process
only, from results that every rank has contributed to.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

import lightning.pytorch as pl
import torch

T = TypeVar("T")


def report_folder(trainer: pl.Trainer) -> Path | None:
    """The run's log folder on the process that writes reports (global rank 0); None on the others.

    Call it on every rank (it joins the broadcast behind ``trainer.log_dir``). None also without a logger:
    a run without a log folder strews no files in the working directory.
    """
    if not trainer.loggers:
        return None
    folder = trainer.log_dir  # a collective: every rank asks
    if folder is None or not trainer.is_global_zero:
        return None
    path = Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    return path


def gather_objects(value: T) -> list[T]:
    """Every process's ``value``, in rank order (``[value]`` in a single process); a collective."""
    if not is_distributed():
        return [value]
    gathered: list[Any] = [None] * torch.distributed.get_world_size()
    torch.distributed.all_gather_object(gathered, value)
    return gathered


def is_distributed() -> bool:
    """Whether this process is one of several (a torch.distributed process group is up)."""
    return torch.distributed.is_available() and torch.distributed.is_initialized()


def is_writer() -> bool:
    """Whether this process writes shared files: the global-zero one, or the only one."""
    return not is_distributed() or torch.distributed.get_rank() == 0


def barrier() -> None:
    """Wait until every process gets here (nothing in a single process)."""
    if is_distributed():
        torch.distributed.barrier()
