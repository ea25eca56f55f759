"""Where trials come from: a d-lfd folder or a LeRobotDataset, behind one small interface.

The data module, the split, the policy and the benchmark ask a :class:`TrialSource` for the trial numbers,
one trial's kinematics (a :class:`~dlfd_lightning.data.dlfd.reader.Trial`), its frames' video jobs for the frame
cache and the views' calibration; :func:`open_source` picks the reader by the folder's format.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Final, Protocol

import numpy as np

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.dlfd.layout import available_trials, check_trials, read_calibration
from dlfd_lightning.data.dlfd.reader import Trial, read_trial
from dlfd_lightning.data.frames import VideoJob
from dlfd_lightning.data.lerobot.layout import is_lerobot_root
from dlfd_lightning.data.lerobot.reader import LeRobotFeatures, LeRobotSource

__all__ = ["FORMATS", "DLfDSource", "TrialSource", "detect_format", "open_source"]

FORMATS: Final = ("auto", "dlfd", "lerobot")
"""``source.format``: ``auto`` reads ``meta/info.json`` as a LeRobotDataset and ``Data/`` as d-lfd."""


class TrialSource(Protocol):
    """What the package reads of a dataset, whatever its layout."""

    root: Path

    def trials(self) -> list[int]:
        """Trial numbers, sorted."""
        ...

    def check_trials(self, trials: Sequence[int]) -> None:
        """Raise a DatasetError naming the requested trials the dataset lacks."""
        ...

    def read(self, number: int, views: Sequence[str] = ()) -> Trial:
        """One trial's kinematics and, for ``views``, its videos and frame indices."""
        ...

    def jobs(self, trial: Trial, views: Sequence[str]) -> list[VideoJob]:
        """The frame cache's job of each view of ``trial`` (read with ``views``)."""
        ...

    def calibration(self, views: Sequence[str]) -> np.ndarray:
        """(V, 24) calibration of ``views``."""
        ...


class DLfDSource:
    """A folder in the d-lfd layout (:mod:`~dlfd_lightning.data.dlfd.reader`).

    Args:
        root: The folder that holds ``Data/``.
        sync: Where the video sync offsets come from (see :func:`~dlfd_lightning.data.dlfd.sync.resolve_sync`).
    """

    def __init__(self, root: str | Path, sync: str = "auto") -> None:
        self.root, self.sync = Path(root), sync

    def __repr__(self) -> str:
        return f"DLfDSource(root={str(self.root)!r})"

    def trials(self) -> list[int]:
        """Trials whose ``Data/<n>/Data.mat`` exists."""
        return available_trials(self.root)

    def check_trials(self, trials: Sequence[int]) -> None:
        """See :func:`~dlfd_lightning.data.dlfd.layout.check_trials`."""
        check_trials(self.root, trials)

    def read(self, number: int, views: Sequence[str] = ()) -> Trial:
        """See :func:`~dlfd_lightning.data.dlfd.reader.read_trial`."""
        return read_trial(self.root, number, views, sync=self.sync)

    def jobs(self, trial: Trial, views: Sequence[str]) -> list[VideoJob]:
        """Each view's video from its start, at the sync rule's frame of every sample."""
        return [VideoJob(trial.videos[v], tuple(int(i) for i in trial.frame_index)) for v in views]

    def calibration(self, views: Sequence[str]) -> np.ndarray:
        """See :func:`~dlfd_lightning.data.dlfd.layout.read_calibration`."""
        return read_calibration(self.root, views)


def detect_format(root: str | Path) -> str:
    """``lerobot`` for a folder with ``meta/info.json``, else ``dlfd``."""
    return "lerobot" if is_lerobot_root(root) else "dlfd"


def open_source(
    root: str | Path, format: str = "auto", features: LeRobotFeatures | None = None, sync: str = "auto"
) -> TrialSource:
    """The reader of ``root`` in ``format`` (``auto``: :func:`detect_format`).

    Raises:
        DatasetError: For an unknown format, or a folder that is not in it.
    """
    if format not in FORMATS:
        raise DatasetError(f"source.format {format!r} is not one of {list(FORMATS)}")
    chosen = detect_format(root) if format == "auto" else format
    if chosen == "lerobot":
        return LeRobotSource(root, features)
    return DLfDSource(root, sync)
