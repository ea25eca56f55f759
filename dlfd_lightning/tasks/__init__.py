"""LightningModules: the shared PoseTask and the models trained by Adam or by the extended Kalman filter."""

from dlfd_lightning.tasks.base import PoseTask, adam, format_table
from dlfd_lightning.tasks.kf_rmlp import KFRMLPTask
from dlfd_lightning.tasks.regression import CNNRegressionTask
from dlfd_lightning.tasks.sequence import RecurrentTask

__all__ = ["CNNRegressionTask", "KFRMLPTask", "PoseTask", "RecurrentTask", "adam", "format_table"]
