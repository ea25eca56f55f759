"""The loggers of a run that configures none: TensorBoard, with Lightning's CSV beside it in the same folder.

Lightning's own default is TensorBoard alone when it is installed, else CSV. The package installs TensorBoard
and keeps both: ``<default_root_dir>/lightning_logs/version_N/`` holds the event files (``tensorboard --logdir
<default_root_dir>``: the losses, every predictor's metrics, the validation plots as images) and
``metrics.csv`` (the same scalars, for a script or a spreadsheet). A config's own ``trainer.logger`` (a logger,
a list, or ``false``) is used as it is.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lightning.pytorch.loggers import CSVLogger, Logger, TensorBoardLogger

__all__ = ["LOGS_NAME", "default_loggers", "wants_default_loggers"]

LOGS_NAME = "lightning_logs"
"""The folder under ``default_root_dir`` that holds one ``version_N`` per run (Lightning's name)."""


def wants_default_loggers(setting: Any) -> bool:
    """Whether a ``trainer.logger`` setting asks for the default: unset (None) or ``true``."""
    return setting is None or setting is True


def default_loggers(root_dir: str | Path) -> list[Logger]:
    """TensorBoard and CSV loggers writing into one new ``<root_dir>/lightning_logs/version_N`` folder.

    TensorBoard comes first: the trainer's ``log_dir`` (where checkpoints and the reports go) is the first
    logger's, the same ``version_N`` folder Lightning's single default logger would give.
    """
    tensorboard = TensorBoardLogger(save_dir=str(root_dir), name=LOGS_NAME, default_hp_metric=False)
    # the same version: CSV would otherwise pick the next free number after TensorBoard created its folder
    csv = CSVLogger(save_dir=str(root_dir), name=LOGS_NAME, version=tensorboard.version)
    # CSV's writer made now, while the new folder is empty: made after TensorBoard's first files, it would warn
    # that it deletes the folder's earlier logs (it only ever writes its own metrics.csv)
    _ = csv.experiment
    return [tensorboard, csv]
