"""LightningModules: the shared PoseTask, the models trained by Adam or by the extended Kalman filter, ensembles."""

from dlfd_lightning.tasks.base import PoseTask, adam
from dlfd_lightning.tasks.ensemble import EnsembleTask
from dlfd_lightning.tasks.kf_rmlp import KFRMLPTask
from dlfd_lightning.tasks.regression import CNNRegressionTask
from dlfd_lightning.tasks.sequence import RecurrentTask

__all__ = ["CNNRegressionTask", "EnsembleTask", "KFRMLPTask", "PoseTask", "RecurrentTask", "adam"]
