"""The trained model in the control loop: one sample at a time, its window kept inside.

A :class:`Policy` wraps a task checkpoint. At every sample the controller hands it the newest frame of each
view and what it measured (:class:`Measurement`: both arms' poses and joints, and the command it sent at the
previous sample); :meth:`Policy.step` returns the next H commanded poses of Arm 2, with their std where the
model gives a band. The policy builds its inputs with the functions the training data is built with
(:func:`~dlfd_lightning.data.state.robot_state`, the frame cache's preprocessing, the feature cache's frozen
encoder), so its outputs are those of batch ``predict`` on the same trial::

    policy = Policy.from_checkpoint("best.ckpt", root="../shared/d-lfd")  # calibration from the root
    policy.reset()                                                         # a new trial
    for frames, measured in stream:                 # frames: {view: (H0, W0, 3) BGR uint8 from the camera}
        action = policy.step(frames, measured)      # action.pose: (H, 7), action.std: (H, 7) or None
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from dlfd_lightning.apps.deploy.checks import checked_output
from dlfd_lightning.apps.deploy.stream import Action, Measurement, StreamingPolicy, Window, calibration_of
from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.evaluation.online import OnlineRule
from dlfd_lightning.io.checkpoints import load_task
from dlfd_lightning.io.encoders import load_encoder
from dlfd_lightning.io.format import ZOO_PREFIX
from dlfd_lightning.models.encoder import FrozenEncoder, ViewEncoder
from dlfd_lightning.tasks.base import PoseTask

__all__ = ["Action", "Measurement", "Policy"]  # the control loop's types live in apps.deploy.stream, beside no torch


class Policy(StreamingPolicy):
    """A task checkpoint run one sample at a time (see the module docstring).

    Args:
        task: the trained task (put in eval mode).
        calibration: (V, C) calibration of the task's views, in its order (a data source's ``calibration``).
        encoder: for a task that reads cached features, the frozen encoder that wrote them.
        online: the :class:`~dlfd_lightning.evaluation.online.OnlineRule` run on each trial's record (the gate,
            the adaptation; the std is the model's, unchanged); None: the one shipped with the task
            (:meth:`~dlfd_lightning.tasks.base.PoseTask.online_rule`); ``OnlineRule()``: the model's poses as
            they are.

    Raises:
        CheckpointError: For a feature-reading task without its encoder, or an encoder of other features.
        DatasetError: For a calibration of the wrong shape.
        ValueError: For a rule of another horizon.
    """

    def __init__(
        self,
        task: PoseTask,
        calibration: np.ndarray,
        encoder: FrozenEncoder | None = None,
        online: OnlineRule | None = None,
    ) -> None:
        spec = task.spec
        if spec.serves_features and encoder is None:
            raise CheckpointError("the model reads cached features: give Policy its encoder (encoder_ckpt)")
        if spec.serves_features and encoder is not None and encoder.identity != spec.encoder_hash:
            raise CheckpointError(
                f"the encoder's features ({encoder.identity[:12]}) are not those the model was trained on "
                f"({spec.encoder_hash[:12]}); give the encoder_ckpt its data used"
            )
        self.task = task.eval()
        super().__init__(spec, calibration, online if online is not None else task.online_rule())
        self.encoder = encoder
        # a task that encodes frames itself: each frame is encoded once, when it arrives, and its features kept
        # for the later windows it is part of (a window of N steps would otherwise encode N V frames a step)
        own = getattr(task, "encoder", None)
        self._frame_encoder = own if isinstance(own, ViewEncoder) and not spec.serves_features else None

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        calibration: np.ndarray | None = None,
        root: str | Path | None = None,
        encoder_ckpt: str | Path | None = None,
        online: OnlineRule | None = None,
    ) -> Policy:
        """The policy of a task checkpoint (read with ``weights_only=True``).

        Args:
            path: the checkpoint (``last.ckpt``, ``best.ckpt``, an ensemble's ``ensemble-calibrated.ckpt``).
            calibration: (V, C) calibration of the model's views; or give ``root``.
            root: a d-lfd folder (its ``calibrationData.csv``) or a LeRobotDataset (its
                ``observation.meta.calibration``) that holds the views' calibration.
            encoder_ckpt: the encoder whose features a feature-reading model was trained on.
            online: the online rule (see the class); None: the one shipped with the model.

        Raises:
            CheckpointError: For a bad checkpoint, or a feature model without its encoder.
            DatasetError: Without calibration or root.
        """
        task, encoder = load_model(path, encoder_ckpt)
        return cls(task, calibration_of(task.spec, calibration, root, "Policy.from_checkpoint"), encoder, online)

    @classmethod
    def from_pretrained(
        cls,
        name: str,
        calibration: np.ndarray | None = None,
        root: str | Path | None = None,
        online: OnlineRule | None = None,
    ) -> Policy:
        """The policy of a model zoo entry (:func:`dlfd_lightning.io.zoo.load_pretrained`; its sha256 checked).

        Args:
            name: the entry's name (``python -m dlfd_lightning zoo list``), with or without ``zoo:``.
            calibration: (V, C) calibration of the entry's views; or give ``root``.
            root: a d-lfd folder (its ``calibrationData.csv``) or a LeRobotDataset (its
                ``observation.meta.calibration``) that holds the views' calibration.
            online: the online rule (see the class); None: the one shipped with the model.

        Raises:
            CheckpointError: For an unknown entry or an altered file.
            DatasetError: Without calibration or root.
        """
        task, encoder = load_model(name if name.startswith(ZOO_PREFIX) else f"{ZOO_PREFIX}{name}")
        return cls(task, calibration_of(task.spec, calibration, root, "Policy.from_pretrained"), encoder, online)

    # Internals -------------------------------------------------------------------------------------------
    def _encode(self, frames: np.ndarray) -> np.ndarray:
        """(V, C, H, W) uint8 frames -> (V, F) float32 features, or the frames for a task without an encoder."""
        if self.encoder is not None:
            features = self.encoder.encode_views(frames, list(self.spec.views))  # (V, F)
            checked_output("the frozen frame encoder", self.sample, features=features)
            return features
        if self._frame_encoder is None:
            return frames
        with torch.no_grad():
            own = self._frame_encoder(torch.from_numpy(frames)[None, None])  # (1, 1, V * F)
        features = own[0, 0].unflatten(-1, (self.spec.num_views, -1)).numpy()  # (V, F)
        checked_output(f"the frame encoder of {type(self.task).__name__}", self.sample, features=features)
        return features

    def _predict(self, window: Window) -> tuple[np.ndarray, np.ndarray | None, None]:
        with torch.no_grad():
            out = self.task.predict_step(self.batch(window), 0)
        band = out.get(K.PRED_STD)  # (1, H, 7) or None
        pose, std = out[K.PRED_POSE][0].numpy(), None if band is None else band[0].numpy()  # (H, 7) each
        checked_output(f"{type(self.task).__name__}.predict_step", window.time, pose=pose, std=std)
        return pose, std, None

    def batch(self, window: Window) -> dict[str, torch.Tensor]:
        """A batch of the one window, laid out as :class:`~dlfd_lightning.data.windows.WindowDataset` serves it."""
        inputs = torch.from_numpy(window.inputs)[None]  # (1, N, V, ...)
        batch = {
            K.STATE: torch.from_numpy(window.state)[None],  # (1, N, D)
            K.CALIBRATION: torch.from_numpy(self.calibration),  # (1, V, C)
            K.PAD_MASK: torch.from_numpy(window.pad)[None],
            K.CURRENT_POSE: torch.from_numpy(window.current_pose)[None],
            K.PREVIOUS_POSE: torch.from_numpy(window.previous_pose)[None],
            K.LAST_COMMAND: torch.from_numpy(window.last_command)[None],
            K.TRIAL: torch.zeros(1, dtype=torch.int64),
            K.TIME: torch.tensor([window.time]),
        }
        if self._frame_encoder is not None:  # the task's own encoder's features: it skips encoding the frames
            batch[K.FRAME_FEATURES] = inputs.flatten(2)  # (1, N, V * F)
        else:
            batch[K.IMAGES] = inputs  # (1, N, V, F) cached-style features, or (1, N, V, C, H, W) frames
        return batch


def load_model(source: str | Path, encoder_ckpt: str | Path | None = None) -> tuple[PoseTask, FrozenEncoder | None]:
    """A zoo entry (``zoo:NAME``, with the encoder its features come from) or a task checkpoint, and its encoder.

    Args:
        source: ``zoo:NAME`` or a task checkpoint's path.
        encoder_ckpt: the encoder when the model reads cached features (default for a zoo entry: the one it names).

    Raises:
        CheckpointError: For an unknown entry, an altered file or a bad checkpoint.
    """
    if isinstance(source, str) and source.startswith(ZOO_PREFIX):
        from dlfd_lightning.io.pretrained import load_pretrained
        from dlfd_lightning.io.zoo import get_weights

        task = load_pretrained(source)
        link = get_weights(source).encoder  # a model of features: its frames go through that entry's encoder
        if encoder_ckpt is None and link is not None:
            encoder_ckpt = f"{ZOO_PREFIX}{link}"
    else:
        task = load_task(source)
    return task, load_encoder(encoder_ckpt)[0] if encoder_ckpt is not None else None
