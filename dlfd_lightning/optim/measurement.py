"""What a step of the extended Kalman filter reads from its closure and what it reports."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

from torch import Tensor


class EKFMeasurement(NamedTuple):
    """What the closure passed to :meth:`~dlfd_lightning.optim.ekf.ExtendedKalmanFilter.step` returns.

    Attributes:
        innovation: ``y - y_hat``, shape ``(M,)`` or ``(B, m)``.
        jacobian: ``d y_hat / d w``: ``(M, n)``, ``(B, m, n)``, or one tensor per parameter, each
            ``(M, *p.shape)`` or ``(B, m, *p.shape)``, in the order of
            :attr:`~dlfd_lightning.optim.ekf.ExtendedKalmanFilter.params`.
        loss: Anything to hand back in :attr:`EKFStepResult.loss` (e.g. the batch's mean squared error).
    """

    innovation: Tensor
    jacobian: Tensor | Sequence[Tensor]
    loss: Tensor | None = None


@dataclass(frozen=True)
class EKFStepResult:
    """Diagnostics of one :meth:`~dlfd_lightning.optim.ekf.ExtendedKalmanFilter.step`.

    Attributes:
        loss: The closure's ``loss``, untouched.
        innovation_norm: Euclidean norm of the innovation, float64 scalar tensor.
        nis: Normalised innovation squared ``xi^T S^-1 xi``; its mean is ``num_outputs`` when the filter's
            covariances are consistent with its errors. NaN when the step was skipped.
        trace_p: Trace of ``P`` after the step (before it when skipped), float64 scalar tensor.
        skipped: Whether the update was skipped because something was non-finite or ``S`` was not positive
            definite.
        q: Process noise used by this step.
        r: Measurement noise used by this step.
        num_outputs: ``M``, the number of scalar measurements in the update.
    """

    loss: Tensor | None
    innovation_norm: Tensor
    nis: Tensor
    trace_p: Tensor
    skipped: bool
    q: float
    r: float
    num_outputs: int
