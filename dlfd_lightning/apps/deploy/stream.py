"""The control loop's side of a policy, without torch: what it is handed, what it answers, and the trial so far.

:class:`StreamingPolicy` checks each sample before it touches the trial (:mod:`~dlfd_lightning.apps.deploy.checks`:
a sample with a NaN, a dropped frame, a jump is refused whole, naming what is wrong), keeps the trial's kinematics
and each sample's model input (:class:`~dlfd_lightning.apps.deploy.history.TrialHistory`), builds the window that
ends at the newest sample exactly as :class:`~dlfd_lightning.data.windows.WindowDataset` lays it out (each
sample's :func:`~dlfd_lightning.data.state.robot_state` row built once, so a step costs the same at every sample),
and applies the model's online rule (:mod:`~dlfd_lightning.evaluation.online`: the gate, the adaptation) on the
trial's own record. After a refused sample :meth:`StreamingPolicy.skip` answers in its place and keeps the
timeline. What runs the model is a subclass's: the PyTorch :class:`~dlfd_lightning.apps.deploy.policy.Policy`, or
the onnxruntime :class:`~dlfd_lightning.apps.deploy.onnx_policy.OnnxPolicy` of an exported model. This module
imports numpy and OpenCV only, so a deployment without torch can import it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dlfd_lightning.apps.deploy.checks import (
    GO_ON,
    MAX_STEP_MM,
    NonFiniteOutput,
    RefusedSample,
    StepError,
    checked_frame,
    checked_measurement,
    refuse,
)
from dlfd_lightning.apps.deploy.history import TrialHistory
from dlfd_lightning.core.constants import POS_SLICE, QUAT_SLICE
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.data.frames import FrameSpec, preprocess_frame
from dlfd_lightning.data.sources import open_source
from dlfd_lightning.evaluation.online import OnlineRule

__all__ = ["Action", "Measurement", "NonFiniteOutput", "RefusedSample", "StepError", "StreamingPolicy", "Window"]


@dataclass(frozen=True)
class Measurement:
    """What the controller knows at sample t besides the frames.

    Attributes:
        arm2_pose: (7,) Arm 2's measured pose (quaternion x, y, z, w; position mm), field d of Data.mat.
        arm2_joints: (6,) Arm 2's joints.
        arm1_pose: (7,) Arm 1's measured pose (field c).
        arm1_joints: (6,) Arm 1's joints.
        last_command: (7,) the command sent to Arm 2 at t-1 (field f of t-1); None at a trial's first sample
            (where one given is checked, then left out: the training windows take f[-1] as the pose d[0]).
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
        stale: 0 for an answer from this sample; k for :meth:`StreamingPolicy.skip`'s, the forecast made k
            samples ago, shifted (the controller decides how stale an answer it still sends).
    """

    pose: np.ndarray
    std: np.ndarray | None
    stale: int = 0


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
        carried: (N,) bool, True where a step's sample was refused and :meth:`StreamingPolicy.skip` carried the
            sample before it forward.
    """

    inputs: np.ndarray
    state: np.ndarray
    pad: np.ndarray
    current_pose: np.ndarray
    previous_pose: np.ndarray
    last_command: np.ndarray
    time: int
    carried: np.ndarray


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
    pose = window.last_command + np.arange(1.0, horizon + 1)[:, None] * step  # (H, 7)
    quat = pose[:, QUAT_SLICE]
    quat /= np.sqrt((quat * quat).sum(-1, keepdims=True))  # unit quaternions
    return pose


def shifted(action: Action) -> Action:
    """The answer one sample later from the same forecast: step h + 1 becomes step h, the last one extrapolated.

    The last step's position moves on by the forecast's own last step and keeps its rotation; its std grows as
    the forecast's does from the step before (never shrinks).
    """
    pose = np.concatenate([action.pose[1:], action.pose[-1:]])  # (H, 7)
    std = None if action.std is None else np.concatenate([action.std[1:], action.std[-1:]])
    if len(pose) > 1:
        pose[-1, POS_SLICE] = 2.0 * action.pose[-1, POS_SLICE] - action.pose[-2, POS_SLICE]
        if std is not None and action.std is not None:
            std[-1] = np.maximum(action.std[-1], 2.0 * action.std[-1] - action.std[-2])
    return Action(pose, std, action.stale + 1)


def _hemisphere(pose: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``pose`` with its quaternion in ``reference``'s hemisphere (a copy when flipped; q and -q are one rotation)."""
    if pose[:4] @ reference[:4] >= 0:
        return pose
    flipped = pose.copy()
    flipped[:4] *= -1
    return flipped


class StreamingPolicy:
    """A model run one sample at a time: the trial's history, its windows, its online rule; subclasses run the model.

    A subclass gives :meth:`_encode` (the sample's (V, C, H, W) uint8 frames -> what a window step holds) and
    :meth:`_predict` (a :class:`Window` -> the (H, 7) poses, their (H, 7) std or None, and the ``last_command``
    forecast where its graph computes one, else None), each raising
    :class:`NonFiniteOutput` (:func:`~dlfd_lightning.apps.deploy.checks.checked_output`) rather than answering a
    value that is not finite.

    A step is all or nothing: a sample that is refused (:class:`RefusedSample`), or whose model or rule answers a
    value that is not finite (:class:`NonFiniteOutput`), leaves the trial's history and its online rule's record
    exactly as they were; :meth:`skip` then answers in its place (docs/deployment.md, "When a sample is bad").

    Args:
        spec: the data the model was trained on (views, window, horizon, image size, state fields).
        calibration: (V, C) calibration of the model's views, in its order (a data source's ``calibration``).
        online: the :class:`~dlfd_lightning.evaluation.online.OnlineRule` of the model's horizon, run on each
            trial's own record as its commands are sent: the gate toward ``last_command``, the adaptation of the
            correction, the band re-scaled; None or kind ``none``: the model's poses as they are.

    Attributes:
        max_step_mm: the farthest an arm's position may move between samples, and the last command may lie from
            Arm 2's position (:data:`~dlfd_lightning.apps.deploy.checks.MAX_STEP_MM`; ``inf`` turns the check off).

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
        self.max_step_mm = MAX_STEP_MM
        self.reset()

    def reset(self) -> None:
        """Forget the trial: the next :meth:`step` is a trial's first sample."""
        self._history = TrialHistory(self.spec.state_fields)
        self._record = self.online.record() if self.online is not None else None
        self._last: Action | None = None

    @property
    def sample(self) -> int:
        """The index in the trial of the next sample :meth:`step` or :meth:`skip` takes."""
        return self._history.length

    def step(self, frames: Mapping[str, np.ndarray], measured: Measurement) -> Action:
        """Take sample t's frames and measurement; return the next H commanded poses.

        Args:
            frames: view -> its newest frame: a decoded (H0, W0, 3) BGR uint8 camera image (resized here as
                the frame cache resizes), or an already preprocessed (C, H, W) uint8 frame of the model's size.
            measured: the sample's kinematics and the command sent at the previous sample.

        Raises:
            RefusedSample: For a missing view or frame, a frame of the wrong shape or type, a field that is missing,
                misshapen or not finite, a quaternion that is not a unit one, or a position that jumps (see
                :attr:`max_step_mm`); nothing of the sample is kept.
            NonFiniteOutput: Where the model or its online rule answers a value that is not finite; nothing of the
                sample is kept.
        """
        history = self._history
        t = history.length
        previous = {"arm2_pose": history.arm2_pose[t - 1], "arm1_pose": history.arm1_pose[t - 1]} if t else None
        values = checked_measurement(measured, t, previous, self.max_step_mm)
        inputs = self._encode(self.model_frames(frames))  # checked and computed first: a bad step leaves nothing
        pose, arm1, sent = values["arm2_pose"], values["arm1_pose"], values.get("last_command")
        if previous is not None and sent is not None:
            # the reader's rule: a trial's quaternions stay in one hemisphere (q and -q are one rotation, and a
            # robot's API may send either), so the state's differences never see a sign jump
            pose = _hemisphere(pose, previous["arm2_pose"])
            arm1 = _hemisphere(arm1, previous["arm1_pose"])
            sent = _hemisphere(sent, pose)
        rows = {"arm2_pose": pose, "arm2_joints": values["arm2_joints"], "arm1_pose": arm1}
        rows["arm1_joints"] = values["arm1_joints"]
        return self._advance(rows, sent if t else None, inputs)

    def skip(self) -> Action:
        """Go on after a refused sample (or one that never came): the last kept sample carried forward.

        The trial gains sample t as a copy of sample t-1 (its kinematics and model input, marked
        :attr:`Window.carried`; the unknown command ``f[t-1]`` taken as the last one known), so the timeline
        stays the recording's; the online rule's record learns nothing from it. The answer is the last answer's
        forecast shifted by one sample (:func:`shifted`; :attr:`Action.stale` counts the samples since the
        model last ran); the model does not run.

        Raises:
            DatasetError: At a trial's first sample, where there is no answer to carry forward (the next
                sample that is kept starts the trial).
        """
        history, last = self._history, self._last
        t = history.length
        if last is None:
            raise DatasetError(
                f"sample {t}: skip() at a trial's first sample has no answer to carry forward; hold the arm: the "
                "next sample that step() keeps starts the trial"
            )
        known = history.arm2_next[t - 2] if t >= 2 else history.arm2_pose[0]  # f[t-2], the last command known
        history.append(history.rows(t - 1), known.copy(), history.inputs(t - 1), carried=True)
        if self._record is not None:
            self._record.skip()
        self._last = shifted(last)
        return self._last

    def model_frames(self, frames: Mapping[str, np.ndarray]) -> np.ndarray:
        """View -> camera image or model-sized frame: the sample's (V, C, H, W) uint8 frames, in the model's order.

        Raises:
            RefusedSample: For a missing view, or a frame that is missing, empty, or of the wrong shape or type.
        """
        t = self._history.length
        if not isinstance(frames, Mapping):
            raise refuse(t, "frames", f"must map each view to its frame, got {type(frames).__name__}")
        missing = [v for v in self.spec.views if v not in frames]
        if missing:
            raise refuse(t, "frames", f"lack the views {missing}; the model reads {list(self.spec.views)}")
        shape = (self.spec.in_chans, *self.spec.image_size)
        per_view = []
        for view in self.spec.views:
            frame = checked_frame(frames[view], view, t, shape)
            if frame.shape != shape:
                small = np.empty(shape, dtype=np.uint8)
                preprocess_frame(frame, self.frame_spec, small)
                frame = small
            per_view.append(frame)
        return np.stack(per_view) if len(per_view) > 1 else per_view[0][None]  # (V, C, H, W)

    def window(self) -> Window:
        """The window that ends at the newest sample."""
        history = self._history
        t = history.length - 1
        inputs, state, pad, carried = history.window(self.spec.window)
        pose = history.arm2_pose  # (T, 7), a view
        return Window(
            inputs=inputs,  # (N, V, ...)
            state=state,  # (N, D)
            pad=pad,
            current_pose=pose[t],
            previous_pose=pose[max(t - 1, 0)],
            last_command=history.arm2_next[t - 1] if t else pose[0],  # f[t-1]; d[0] at a trial's first sample
            time=t,
            carried=carried,
        )

    def _advance(self, rows: dict[str, np.ndarray], sent: np.ndarray | None, inputs: np.ndarray) -> Action:
        """Keep sample t and answer; on any error the sample is forgotten again (the record never took it)."""
        history = self._history
        history.append(rows, sent, inputs)
        try:
            self._check_state(history.length - 1)
            window = self.window()
            pose, std, base = self._predict(window)
            if self._record is not None:
                if base is None:
                    base = last_command_baseline(window, self.spec.horizon)
                try:
                    pose, std = self._record.step(sent, pose, base, std)
                except DatasetError as err:  # the record refuses a value that is not finite, keeping its state
                    raise NonFiniteOutput(f"{err}; {GO_ON}", window.time, "online rule") from err
        except BaseException:
            history.pop()
            raise
        self._last = Action(pose, std)
        return self._last

    def _check_state(self, t: int) -> None:
        """Refuse sample t where its float32 state row is not finite: a finite float64 value past float32's range."""
        row = self._history.state(t)  # (D,)
        if np.isfinite(row.sum()):
            return
        bad, start = int(np.flatnonzero(~np.isfinite(row))[0]), 0
        for name, size in self.spec.state_fields:
            if bad < start + size:
                raise refuse(
                    t, f"the robot state's {name}[{bad - start}]", "overflows float32 (the model's input type)"
                )
            start += size

    # What a subclass gives -----------------------------------------------------------------------------------
    def _encode(self, frames: np.ndarray) -> np.ndarray:
        """(V, C, H, W) uint8 frames of one sample -> what each window step holds for it."""
        raise NotImplementedError

    def _predict(self, window: Window) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """The window -> the model's (H, 7) float64 poses, their std and the rule's baseline.

        Returns:
            The poses, their (H, 7) std (None without a band), and the (H, 7) ``last_command`` forecast the online
            rule falls back to where the model computes it (None: :func:`last_command_baseline` gives it).
        """
        raise NotImplementedError
