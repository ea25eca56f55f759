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

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError, DatasetError
from dlfd_lightning.data.frames import FrameSpec, preprocess_frame
from dlfd_lightning.data.reader import align_quaternions
from dlfd_lightning.data.sources import open_source
from dlfd_lightning.data.state import last_commands, robot_state
from dlfd_lightning.evaluation.baselines import last_command as baseline_last_command
from dlfd_lightning.evaluation.deferral import shrink_toward
from dlfd_lightning.evaluation.online_gate import OnlineGate, TrialRecord
from dlfd_lightning.io.checkpoints import load_task
from dlfd_lightning.io.encoders import load_encoder
from dlfd_lightning.io.format import ZOO_PREFIX
from dlfd_lightning.models.encoder import FrozenEncoder, ViewEncoder
from dlfd_lightning.tasks.base import PoseTask


@dataclass(frozen=True)
class Measurement:
    """What the controller knows at sample t besides the frames.

    Attributes:
        arm2_pose: (7,) Arm 2's measured pose (quaternion x, y, z, w; position mm), field d of Data.mat.
        arm2_joints: (6,) Arm 2's joints.
        arm1_pose: (7,) Arm 1's measured pose (field c).
        arm1_joints: (6,) Arm 1's joints.
        last_command: (7,) the command sent to Arm 2 at t-1 (field f of t-1); None at a trial's first sample.
    """

    arm2_pose: np.ndarray
    arm2_joints: np.ndarray
    arm1_pose: np.ndarray
    arm1_joints: np.ndarray
    last_command: np.ndarray | None = None


@dataclass(frozen=True)
class Action:
    """The policy's answer at one sample.

    Attributes:
        pose: (H, 7) the next H commanded poses of Arm 2 (f[t] .. f[t+H-1]).
        std: (H, 7) their std (pose units; calibrated if the checkpoint's band is), or None for a model
            without a band.
    """

    pose: np.ndarray
    std: np.ndarray | None


class _Kinematics:
    """The trial's kinematics so far as (T, k) arrays, the columns :func:`robot_state` reads from a trial.

    Rows are appended into arrays that double when full, so a step costs the same at every sample of a trial
    (amortised) and reading the columns copies nothing: they are views of the filled rows.
    """

    NAMES = ("arm2_pose", "arm2_joints", "arm1_pose", "arm1_joints", "arm2_next")

    def __init__(self) -> None:
        self.length = 0
        self._arrays: dict[str, np.ndarray] = {}

    def append(self, **rows: np.ndarray) -> None:
        """Add one sample's row of every column."""
        if not self._arrays:
            self._arrays = {name: np.empty((64, len(rows[name]))) for name in self.NAMES}
        if self.length == len(self._arrays["arm2_pose"]):  # full: double, so appends stay O(1) amortised
            self._arrays = {name: np.concatenate([a, np.empty_like(a)]) for name, a in self._arrays.items()}
        for name in self.NAMES:
            self._arrays[name][self.length] = rows[name]
        self.length += 1

    def __getattr__(self, name: str) -> np.ndarray:
        if name in _Kinematics.NAMES:
            return self._arrays[name][: self.length]  # (T, k), a view
        raise AttributeError(name)


@dataclass
class _History:
    """The trial so far: its kinematics, and each sample's model input (and frame features)."""

    kinematics: _Kinematics = field(default_factory=_Kinematics)
    inputs: list[np.ndarray] = field(default_factory=list)  # per sample (V, C, H, W) frames or (V, F) features
    frame_features: list[torch.Tensor] = field(default_factory=list)  # per sample (V * F,): the task's own encoder


class Policy:
    """A task checkpoint run one sample at a time (see the module docstring).

    Args:
        task: the trained task (put in eval mode).
        calibration: (V, C) calibration of the task's views, in its order (a data source's ``calibration``).
        encoder: for a task that reads cached features, the frozen encoder that wrote them.
        gate: an :class:`~dlfd_lightning.evaluation.online_gate.OnlineGate` of the task's horizon: each trial's
            forecasts fall back toward ``last_command`` as the model's record on the trial so far falls behind
            (its std is the model's, unchanged); None: the model's poses as they are.

    Raises:
        CheckpointError: For a feature-reading task without its encoder, or an encoder of other features.
        DatasetError: For a calibration of the wrong shape.
    """

    def __init__(
        self,
        task: PoseTask,
        calibration: np.ndarray,
        encoder: FrozenEncoder | None = None,
        gate: OnlineGate | None = None,
    ) -> None:
        spec = task.spec
        if gate is not None and (len(gate.width) != spec.horizon or len(gate.warmup) != spec.horizon):
            raise ValueError(
                f"gate has {len(gate.width)} widths and {len(gate.warmup)} warmups; the model predicts "
                f"{spec.horizon} steps"
            )
        if spec.serves_features and encoder is None:
            raise CheckpointError("the model reads cached features: give Policy its encoder (encoder_ckpt)")
        if spec.serves_features and encoder is not None and encoder.identity != spec.encoder_hash:
            raise CheckpointError(
                f"the encoder's features ({encoder.identity[:12]}) are not those the model was trained on "
                f"({spec.encoder_hash[:12]}); give the encoder_ckpt its data used"
            )
        if calibration.shape != (spec.num_views, spec.calibration_dim):
            raise DatasetError(
                f"calibration must be ({spec.num_views}, {spec.calibration_dim}) for views {list(spec.views)}, "
                f"got {calibration.shape}"
            )
        self.task = task.eval()
        self.spec = spec
        self.encoder = encoder
        self.frame_spec = FrameSpec(spec.image_size, grayscale=spec.in_chans == 1)
        self.calibration = torch.as_tensor(calibration, dtype=torch.float32)[None]  # (1, V, C)
        # a task that encodes frames itself: each frame is encoded once, when it arrives, and its features kept
        # for the later windows it is part of (a window of N steps would otherwise encode N V frames a step)
        own = getattr(task, "encoder", None)
        self._frame_encoder = own if isinstance(own, ViewEncoder) and not spec.serves_features else None
        self.gate = gate
        self.reset()

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        calibration: np.ndarray | None = None,
        root: str | Path | None = None,
        encoder_ckpt: str | Path | None = None,
        gate: OnlineGate | None = None,
    ) -> Policy:
        """The policy of a task checkpoint (read with ``weights_only=True``).

        Args:
            path: the checkpoint (``last.ckpt``, ``best.ckpt``, an ensemble's ``ensemble-calibrated.ckpt``).
            calibration: (V, C) calibration of the model's views; or give ``root``.
            root: a d-lfd folder (its ``calibrationData.csv``) or a LeRobotDataset (its
                ``observation.meta.calibration``) that holds the views' calibration.
            encoder_ckpt: the encoder whose features a feature-reading model was trained on.
            gate: the trial-record gate toward ``last_command`` (see the class), or None.

        Raises:
            CheckpointError: For a bad checkpoint, or a feature model without its encoder.
            DatasetError: Without calibration or root.
        """
        task = load_task(path)
        encoder = load_encoder(encoder_ckpt)[0] if encoder_ckpt is not None else None
        return cls(task, _calibration_of(task, calibration, root, "Policy.from_checkpoint"), encoder, gate)

    @classmethod
    def from_pretrained(
        cls,
        name: str,
        calibration: np.ndarray | None = None,
        root: str | Path | None = None,
        gate: OnlineGate | None = None,
    ) -> Policy:
        """The policy of a model zoo entry (:func:`dlfd_lightning.io.zoo.load_pretrained`; its sha256 checked).

        Args:
            name: the entry's name (``python -m dlfd_lightning zoo list``), with or without ``zoo:``.
            calibration: (V, C) calibration of the entry's views; or give ``root``.
            root: a d-lfd folder (its ``calibrationData.csv``) or a LeRobotDataset (its
                ``observation.meta.calibration``) that holds the views' calibration.
            gate: the trial-record gate toward ``last_command`` (see the class), or None.

        Raises:
            CheckpointError: For an unknown entry or an altered file.
            DatasetError: Without calibration or root.
        """
        from dlfd_lightning.io.pretrained import load_pretrained
        from dlfd_lightning.io.zoo import get_weights

        task = load_pretrained(name)
        link = get_weights(name).encoder  # a model of features: its frames go through that entry's encoder
        encoder = load_encoder(f"{ZOO_PREFIX}{link}")[0] if link is not None else None
        return cls(task, _calibration_of(task, calibration, root, "Policy.from_pretrained"), encoder, gate)

    def reset(self) -> None:
        """Forget the trial: the next :meth:`step` is a trial's first sample."""
        self._history = _History()
        self._record = TrialRecord(self.gate) if self.gate is not None else None

    def step(self, frames: Mapping[str, np.ndarray], measured: Measurement) -> Action:
        """Take sample t's frames and measurement; return the next H commanded poses.

        Args:
            frames: view -> its newest frame: a decoded (H0, W0, 3) BGR uint8 camera image (resized here as
                the frame cache resizes), or an already preprocessed (C, H, W) uint8 frame of the model's size.
            measured: the sample's kinematics and the command sent at the previous sample.

        Raises:
            DatasetError: For a missing view or a frame of the wrong shape or type.
        """
        history = self._history
        kinematics = history.kinematics
        inputs = self._inputs(frames)  # checked and computed before the history changes: a bad step leaves none
        pose = np.asarray(measured.arm2_pose, dtype=np.float64)
        if kinematics.length:
            if measured.last_command is None:
                raise DatasetError("Measurement.last_command is None after a trial's first sample: give f[t-1]")
            if np.dot(pose[:4], kinematics.arm2_pose[-1][:4]) < 0:  # the reader's rule: one hemisphere in a trial
                pose = np.concatenate([-pose[:4], pose[4:]])
            sent = align_quaternions(np.asarray(measured.last_command, dtype=np.float64)[None], pose[None])[0]
            kinematics.arm2_next[-1] = sent  # the command of t-1, now known
            if self._record is not None:
                self._record.command_sent(sent)  # the label of earlier forecasts, now known
        kinematics.append(
            arm2_pose=pose,
            arm2_joints=np.asarray(measured.arm2_joints, dtype=np.float64),
            arm1_pose=np.asarray(measured.arm1_pose, dtype=np.float64),
            arm1_joints=np.asarray(measured.arm1_joints, dtype=np.float64),
            arm2_next=pose,  # placeholder for f[t]: never read for sample t
        )
        history.inputs.append(inputs)
        if self._frame_encoder is not None:
            with torch.no_grad():
                features = self._frame_encoder(torch.from_numpy(inputs)[None, None])  # (1, 1, V * F)
            history.frame_features.append(features[0, 0])
        batch = self._batch()
        with torch.no_grad():
            out = self.task.predict_step(batch, 0)
        std = out.get(K.PRED_STD)
        pose = out[K.PRED_POSE][0].numpy()  # (H, 7)
        if self._record is not None:
            base = baseline_last_command(
                batch[K.CURRENT_POSE], batch[K.PREVIOUS_POSE], batch[K.LAST_COMMAND], self.spec.horizon
            )[0].numpy()  # (H, 7)
            share = self._record.share()  # (H,) from the forecasts whose commands were sent
            self._record.forecast(pose, base)
            pose = shrink_toward(pose[None], base[None], share[None])[0]
        return Action(pose, None if std is None else std[0].numpy())

    # Internals -------------------------------------------------------------------------------------------
    def _inputs(self, frames: Mapping[str, np.ndarray]) -> np.ndarray:
        """The sample's frames, preprocessed, and encoded for a feature model: (V, C, H, W) or (V, F)."""
        missing = [v for v in self.spec.views if v not in frames]
        if missing:
            raise DatasetError(f"frames lack the views {missing}; the model reads {list(self.spec.views)}")
        shape = (self.spec.in_chans, *self.spec.image_size)
        per_view = []
        for view in self.spec.views:
            frame = np.asarray(frames[view])
            if frame.dtype != np.uint8:
                raise DatasetError(f"frame of view {view!r} must be uint8, got {frame.dtype}")
            if frame.shape != shape:
                if frame.ndim != 3 or frame.shape[2] != 3:
                    raise DatasetError(
                        f"frame of view {view!r} must be a (H0, W0, 3) BGR image or a {shape} frame, got {frame.shape}"
                    )
                small = np.empty(shape, dtype=np.uint8)
                preprocess_frame(frame, self.frame_spec, small)
                frame = small
            per_view.append(frame)
        stacked = np.stack(per_view)  # (V, C, H, W)
        if self.encoder is None:
            return stacked
        return self.encoder.encode_views(stacked, list(self.spec.views))  # (V, F)

    def _batch(self) -> dict[str, torch.Tensor]:
        """A batch of one window ending at the newest sample, laid out as :class:`WindowDataset` serves it."""
        history = self._history
        columns: Any = history.kinematics
        t = columns.length - 1
        n = self.spec.window
        steps = np.arange(t - n + 1, t + 1)  # (N,)
        pad = steps < 0
        steps = np.maximum(steps, 0)  # the first sample repeated where the window starts before the trial
        state = robot_state(columns, self.spec.state_fields, rows=steps)  # (N, D): the window's rows only
        current = columns.arm2_pose  # (T, 7), a view
        sent = last_commands(current, columns.arm2_next, rows=np.array([t]))[0]  # f[t-1], the pose at t = 0
        images = np.stack([history.inputs[s] for s in steps])  # (N, V, ...)
        batch = {
            K.IMAGES: torch.from_numpy(images)[None],
            K.STATE: torch.from_numpy(state.astype(np.float32))[None],  # (1, N, D)
            K.CALIBRATION: self.calibration,
            K.PAD_MASK: torch.from_numpy(pad)[None],
            K.CURRENT_POSE: torch.from_numpy(current[t])[None],
            K.PREVIOUS_POSE: torch.from_numpy(current[max(t - 1, 0)])[None],
            K.LAST_COMMAND: torch.from_numpy(sent)[None],
            K.TRIAL: torch.zeros(1, dtype=torch.int64),
            K.TIME: torch.tensor([t]),
        }
        if history.frame_features:
            batch[K.FRAME_FEATURES] = torch.stack([history.frame_features[s] for s in steps])[None]  # (1, N, V*F)
        return batch


def _calibration_of(task: PoseTask, calibration: np.ndarray | None, root: str | Path | None, caller: str) -> np.ndarray:
    """The given calibration, else that of the task's views read from ``root``."""
    if calibration is not None:
        return calibration
    if root is None:
        raise DatasetError(f"{caller} needs the views' calibration: give calibration or root")
    return open_source(root).calibration(list(task.spec.views))
