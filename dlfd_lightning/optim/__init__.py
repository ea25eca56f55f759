"""Optimisers: the extended Kalman filter as a torch.optim.Optimizer."""

from dlfd_lightning.optim.ekf import EKFMeasurement, EKFStepResult, ExtendedKalmanFilter

__all__ = ["EKFMeasurement", "EKFStepResult", "ExtendedKalmanFilter"]
