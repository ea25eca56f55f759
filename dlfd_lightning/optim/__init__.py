"""Optimisers: the extended Kalman filter as a torch.optim.Optimizer, and its settings."""

from dlfd_lightning.optim.ekf import EKFMeasurement, EKFStepResult, ExtendedKalmanFilter
from dlfd_lightning.optim.settings import EKFMode, EKFSettings

__all__ = ["EKFMeasurement", "EKFMode", "EKFSettings", "EKFStepResult", "ExtendedKalmanFilter"]
