"""dlfd_lightning: deep robot learning from demonstrations with PyTorch Lightning.

The models of the da Vinci needle-insertion study: per-frame CNN encoders, recurrent heads and an
extended-Kalman-filter trained recurrent MLP, on windows of multi-view video and robot kinematics, scored
beside the trivial predictors with a leakage-free protocol.

The public names are imported on first use, so ``import dlfd_lightning.data.frames`` (in a cache-building
thread or a generator process, say) does not pay for torch and Lightning::

    from dlfd_lightning import DLfDDataModule, CNNRegressionTask, load_pretrained, Policy

The package is in layers, each importing only from those below it (``docs/architecture.md``): ``core``,
``optim``, ``models``, ``evaluation``, ``data``, ``io``, ``datamodules``, ``tasks``, ``training``, ``apps``,
``commands``, and ``main`` (the command line's dispatch).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dlfd_lightning.core import moved
from dlfd_lightning.core.lazy import lazy_exports
from dlfd_lightning.core.quiet import silence_third_party_notices

__version__ = "1.0.0"

# public name -> the module that defines it
_EXPORTS = {
    "DataSpec": "dlfd_lightning.core.spec",
    "DLfDDataModule": "dlfd_lightning.datamodules.dlfd",
    "PoseTask": "dlfd_lightning.tasks.base",
    "CNNRegressionTask": "dlfd_lightning.tasks.regression",
    "RecurrentTask": "dlfd_lightning.tasks.sequence",
    "KFRMLPTask": "dlfd_lightning.tasks.kf_rmlp",
    "EnsembleTask": "dlfd_lightning.tasks.ensemble",
    "train_ensemble": "dlfd_lightning.training.ensemble_training",
    "ExtendedKalmanFilter": "dlfd_lightning.optim.ekf",
    "load_pretrained": "dlfd_lightning.io.pretrained",
    "Policy": "dlfd_lightning.apps.deploy.policy",
    "OnnxPolicy": "dlfd_lightning.apps.deploy.onnx_policy",
    "Measurement": "dlfd_lightning.apps.deploy.stream",
    "PoseErrors": "dlfd_lightning.evaluation.metrics",
    "CheckpointError": "dlfd_lightning.core.errors",
    "DatasetError": "dlfd_lightning.core.errors",
}

__all__ = [
    "CNNRegressionTask",
    "CheckpointError",
    "DLfDDataModule",
    "DataSpec",
    "DatasetError",
    "EnsembleTask",
    "ExtendedKalmanFilter",
    "KFRMLPTask",
    "Measurement",
    "OnnxPolicy",
    "Policy",
    "PoseErrors",
    "PoseTask",
    "RecurrentTask",
    "__version__",
    "load_pretrained",
    "train_ensemble",
]

if TYPE_CHECKING:
    from dlfd_lightning.apps.deploy.onnx_policy import OnnxPolicy
    from dlfd_lightning.apps.deploy.policy import Policy
    from dlfd_lightning.apps.deploy.stream import Measurement
    from dlfd_lightning.core.errors import CheckpointError, DatasetError
    from dlfd_lightning.core.spec import DataSpec
    from dlfd_lightning.datamodules.dlfd import DLfDDataModule
    from dlfd_lightning.evaluation.metrics import PoseErrors
    from dlfd_lightning.io.pretrained import load_pretrained
    from dlfd_lightning.optim.ekf import ExtendedKalmanFilter
    from dlfd_lightning.tasks.base import PoseTask
    from dlfd_lightning.tasks.ensemble import EnsembleTask
    from dlfd_lightning.tasks.kf_rmlp import KFRMLPTask
    from dlfd_lightning.tasks.regression import CNNRegressionTask
    from dlfd_lightning.tasks.sequence import RecurrentTask
    from dlfd_lightning.training.ensemble_training import train_ensemble


__getattr__, __dir__ = lazy_exports("dlfd_lightning", _EXPORTS, moved.moved_message)
moved.install()  # an import of a module name of 0.x fails naming where its names are now
silence_third_party_notices()  # Lightning's tips and the deprecations its own code triggers, for library use too
