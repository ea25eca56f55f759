"""Data: the readers (d-lfd, LeRobotDataset), the writers, the caches, windows, statistics.

The d-lfd reader, the LeRobotDataset reader and writer, the synthetic generator, the keyed caches of frames and
features, windows, statistics and samplers.

Nothing here imports models or tasks: the feature cache gets its encoder as a function from its caller.
The names are imported on first use, so a generator process that imports ``dlfd_lightning.data.synthetic.dataset``
does not also load torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dlfd_lightning.core.lazy import lazy_exports

_EXPORTS = {
    "Trial": "dlfd_lightning.data.dlfd.reader",
    "read_trial": "dlfd_lightning.data.dlfd.reader",
    "read_calibration": "dlfd_lightning.data.dlfd.reader",
    "available_trials": "dlfd_lightning.data.dlfd.reader",
    "write_synthetic_dataset": "dlfd_lightning.data.synthetic.dataset",
    "LeRobotFeatures": "dlfd_lightning.data.lerobot.reader",
    "LeRobotSource": "dlfd_lightning.data.lerobot.reader",
    "LeRobotWriter": "dlfd_lightning.data.lerobot.writer",
    "open_source": "dlfd_lightning.data.sources",
    "ArrayStore": "dlfd_lightning.data.store",
    "FrameCache": "dlfd_lightning.data.frames",
    "FrameSpec": "dlfd_lightning.data.frames",
    "VideoJob": "dlfd_lightning.data.frames",
    "FeatureCache": "dlfd_lightning.data.features",
    "FeatureJob": "dlfd_lightning.data.features",
    "TrialSequence": "dlfd_lightning.data.windows",
    "WindowDataset": "dlfd_lightning.data.windows",
    "fit_stats": "dlfd_lightning.data.stats",
}

__all__ = [
    "ArrayStore",
    "FeatureCache",
    "FeatureJob",
    "FrameCache",
    "FrameSpec",
    "LeRobotFeatures",
    "LeRobotSource",
    "LeRobotWriter",
    "Trial",
    "TrialSequence",
    "VideoJob",
    "WindowDataset",
    "available_trials",
    "fit_stats",
    "open_source",
    "read_calibration",
    "read_trial",
    "write_synthetic_dataset",
]

if TYPE_CHECKING:
    from dlfd_lightning.data.dlfd.reader import Trial, available_trials, read_calibration, read_trial
    from dlfd_lightning.data.features import FeatureCache, FeatureJob
    from dlfd_lightning.data.frames import FrameCache, FrameSpec, VideoJob
    from dlfd_lightning.data.lerobot.reader import LeRobotFeatures, LeRobotSource
    from dlfd_lightning.data.lerobot.writer import LeRobotWriter
    from dlfd_lightning.data.sources import open_source
    from dlfd_lightning.data.stats import fit_stats
    from dlfd_lightning.data.store import ArrayStore
    from dlfd_lightning.data.synthetic.dataset import write_synthetic_dataset
    from dlfd_lightning.data.windows import TrialSequence, WindowDataset


__getattr__, __dir__ = lazy_exports("dlfd_lightning.data", _EXPORTS)
