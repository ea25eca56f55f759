"""The control loop's side of a policy, without torch: what it is handed, what it answers, and the trial so far.

:class:`StreamingPolicy` keeps a trial's kinematics and each sample's model input, builds the window that ends
at the newest sample exactly as :class:`~dlfd_lightning.data.windows.WindowDataset` lays it out (with
:func:`~dlfd_lightning.data.state.robot_state` on the window's rows alone, so a step costs the same at every
sample), and applies the model's online rule (:mod:`~dlfd_lightning.evaluation.online`: the gate, the
adaptation) on the trial's own record. What runs the model is a subclass's: the PyTorch
:class:`~dlfd_lightning.apps.deploy.policy.Policy`, or the onnxruntime
:class:`~dlfd_lightning.apps.deploy.onnx_policy.OnnxPolicy` of an exported model. This module imports numpy and
OpenCV only, so a deployment without torch can import it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dlfd_lightning.core.constants import QUAT_SLICE
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.data.frames import FrameSpec, preprocess_frame
from dlfd_lightning.data.poses import align_quaternions
from dlfd_lightning.data.sources import open_source
from dlfd_lightning.data.state import last_commands, robot_state
from dlfd_lightning.evaluation.online import OnlineRule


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
        std: (H, 7) their std (pose units; calibrated if the model's band is), or None for a model
            without a band.
    """

    pose: np.ndarray
    std: np.ndarray | None


@dataclass(frozen=True)
class Window:
    """The model's inputs at the newest sample t, laid out as one window of the training data (no batch axis).

    Attributes:
        inputs: (N, V, ...) each step's model input: (V, F) float32 features or (V, C, H, W) uint8 frames.
        state: (N, D) float32 robot state, raw units.
        pad: (N,) bool, True where the window reaches before the trial's first sample (the first repeated).
        current_pose: (7,) float64 Arm 2's pose at t.
        previous_pose: (7,) float64 Arm 2's pose at t-1 (at t at a trial's first sample).
        last_command: (7,) float64 the command sent at t-1 (the pose at t at a trial's first sample).
        time: t.
    """

    inputs: np.ndarray
    state: np.ndarray
    pad: np.ndarray
    current_pose: np.ndarray
    previous_pose: np.ndarray
    last_command: np.ndarray
    time: int


class Kinematics:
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
        if name in Kinematics.NAMES:
            return self._arrays[name][: self.length]  # (T, k), a view
        raise AttributeError(name)


def calibration_of(spec: DataSpec, calibration: np.ndarray | None, root: str | Path | None, caller: str) -> np.ndarray:
    """The given (V, C) calibration, else that of the model's views read from ``root``.

    ``root`` is a d-lfd folder (its ``calibrationData.csv``) or a LeRobotDataset (its
    ``observation.meta.calibration``).

    Raises:
        DatasetError: Without either (``caller`` names the constructor the user called).
    """
    if calibration is not None:
        return calibration
    if root is None:
        raise DatasetError(f"{caller} needs the views' calibration: give calibration or root")
    return open_source(root).calibration(list(spec.views))


def last_command_baseline(window: Window, horizon: int) -> np.ndarray:
    """(H, 7) the ``last_command`` baseline at the window's sample: f[t-1] plus h times the last measured step.

    The numpy twin of :func:`dlfd_lightning.evaluation.baselines.last_command`, for the gate of a policy
    without torch.
    """
    step = window.current_pose - window.previous_pose  # (7,)
    pose = window.last_command[None] + np.arange(1, horizon + 1)[:, None] * step[None]  # (H, 7)
    pose[:, QUAT_SLICE] /= np.linalg.norm(pose[:, QUAT_SLICE], axis=-1, keepdims=True)  # unit quaternions
    return pose


class StreamingPolicy:
    """A model run one sample at a time: the trial's history, its windows, its online rule; subclasses run the model.

    A subclass gives :meth:`_encode` (the sample's (V, C, H, W) uint8 frames -> what a window step holds) and
    :meth:`_predict` (a :class:`Window` -> the (H, 7) poses and their (H, 7) std or None).

    Args:
        spec: the data the model was trained on (views, window, horizon, image size, state fields).
        calibration: (V, C) calibration of the model's views, in its order (a data source's ``calibration``).
        online: the :class:`~dlfd_lightning.evaluation.online.OnlineRule` of the model's horizon, run on each
            trial's own record as its commands are sent: the gate toward ``last_command``, the adaptation of the
            correction (the std is the model's, unchanged); None or kind ``none``: the model's poses as they are.

    Raises:
        DatasetError: For a calibration of the wrong shape.
        ValueError: For a rule of another horizon.
    """

    def __init__(self, spec: DataSpec, calibration: np.ndarray, online: OnlineRule | None = None) -> None:
        if calibration.shape != (spec.num_views, spec.calibration_dim):
            raise DatasetError(
                f"calibration must be ({spec.num_views}, {spec.calibration_dim}) for views {list(spec.views)}, "
                f"got {calibration.shape}"
            )
        if online is not None and online.horizon not in (None, spec.horizon):
            raise ValueError(f"the online rule has {online.horizon} steps; the model predicts {spec.horizon}")
        self.spec = spec
        self.calibration = np.ascontiguousarray(calibration, dtype=np.float32)[None]  # (1, V, C)
        self.frame_spec = FrameSpec(spec.image_size, grayscale=spec.in_chans == 1)
        self.online = online if online is not None and online.kind != "none" else None
        self.reset()

    def reset(self) -> None:
        """Forget the trial: the next :meth:`step` is a trial's first sample."""
        self._kinematics = Kinematics()
        self._inputs: list[Any] = []  # per sample, what _encode returned
        self._record = self.online.record() if self.online is not None else None

    def step(self, frames: Mapping[str, np.ndarray], measured: Measurement) -> Action:
        """Take sample t's frames and measurement; return the next H commanded poses.

        Args:
            frames: view -> its newest frame: a decoded (H0, W0, 3) BGR uint8 camera image (resized here as
                the frame cache resizes), or an already preprocessed (C, H, W) uint8 frame of the model's size.
            measured: the sample's kinematics and the command sent at the previous sample.

        Raises:
            DatasetError: For a missing view or a frame of the wrong shape or type, or a missing last command.
        """
        kinematics = self._kinematics
        inputs = self._encode(self.model_frames(frames))  # checked and computed first: a bad step leaves nothing
        pose = np.asarray(measured.arm2_pose, dtype=np.float64)
        arm1 = np.asarray(measured.arm1_pose, dtype=np.float64)
        if kinematics.length:
            if measured.last_command is None:
                raise DatasetError("Measurement.last_command is None after a trial's first sample: give f[t-1]")
            # the reader's rule: a trial's quaternions stay in one hemisphere (q and -q are one rotation, and a
            # robot's API may send either), so the state's differences never see a sign jump
            pose = align_quaternions(pose[None], kinematics.arm2_pose[-1][None])[0]
            arm1 = align_quaternions(arm1[None], kinematics.arm1_pose[-1][None])[0]
            sent = align_quaternions(np.asarray(measured.last_command, dtype=np.float64)[None], pose[None])[0]
            kinematics.arm2_next[-1] = sent  # the command of t-1, now known
            if self._record is not None:
                self._record.command_sent(sent)  # the label of earlier forecasts, now known
        kinematics.append(
            arm2_pose=pose,
            arm2_joints=np.asarray(measured.arm2_joints, dtype=np.float64),
            arm1_pose=arm1,
            arm1_joints=np.asarray(measured.arm1_joints, dtype=np.float64),
            arm2_next=pose,  # placeholder for f[t]: never read for sample t
        )
        self._inputs.append(inputs)
        window = self.window()
        pose, std = self._predict(window)
        if self._record is not None:
            pose, std = self._record.adjust(pose, last_command_baseline(window, self.spec.horizon), std)
        return Action(pose, std)

    def model_frames(self, frames: Mapping[str, np.ndarray]) -> np.ndarray:
        """View -> camera image or model-sized frame: the sample's (V, C, H, W) uint8 frames, in the model's order.

        Raises:
            DatasetError: For a missing view, or a frame of the wrong shape or type.
        """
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
        return np.stack(per_view)  # (V, C, H, W)

    def window(self) -> Window:
        """The window that ends at the newest sample."""
        columns: Any = self._kinematics
        t = columns.length - 1
        steps = np.arange(t - self.spec.window + 1, t + 1)  # (N,)
        pad = steps < 0
        steps = np.maximum(steps, 0)  # the first sample repeated where the window starts before the trial
        current = columns.arm2_pose  # (T, 7), a view
        return Window(
            inputs=np.stack([self._inputs[s] for s in steps]),  # (N, V, ...)
            state=robot_state(columns, self.spec.state_fields, rows=steps).astype(np.float32),  # (N, D)
            pad=pad,
            current_pose=current[t],
            previous_pose=current[max(t - 1, 0)],
            last_command=last_commands(current, columns.arm2_next, rows=np.array([t]))[0],  # f[t-1]; d[0] at 0
            time=t,
        )

    # What a subclass gives -----------------------------------------------------------------------------------
    def _encode(self, frames: np.ndarray) -> np.ndarray:
        """(V, C, H, W) uint8 frames of one sample -> what each window step holds for it."""
        raise NotImplementedError

    def _predict(self, window: Window) -> tuple[np.ndarray, np.ndarray | None]:
        """The window -> (H, 7) float64 poses and their (H, 7) std, or None without a band."""
        raise NotImplementedError
