"""LightningDataModules: windowed multi-view needle-insertion sequences, split by trial."""

from dlfd_lightning.datamodules.dlfd import DLfDDataModule, split_trials

__all__ = ["DLfDDataModule", "split_trials"]
