"""LightningDataModules: windowed multi-view needle-insertion sequences, split by trial."""

from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.datamodules.settings import Frames, Loader, Source, Split, State, Synthetic, Windows
from dlfd_lightning.datamodules.split import split_trials

__all__ = ["DLfDDataModule", "Frames", "Loader", "Source", "Split", "State", "Synthetic", "Windows", "split_trials"]
