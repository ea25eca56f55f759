"""Export a d-lfd folder (the real release or synthetic data) as a LeRobotDataset v3.0: one episode per trial.

Per frame (one per robot sample, the synchronised video frames):

* ``observation.state`` (26): Arm 2's pose (qx, qy, qz, qw, x_mm, y_mm, z_mm) and 6 joints, then Arm 1's, each
  element named ``arm2.qx`` .. ``arm1.joint6`` (the names of LeRobot's own export of the shared fixture);
* ``action`` (7): Arm 2's commanded pose, field f of Data.mat (``arm2.cmd.qx`` ..): the learning target;

  with ``state="commands"``, ``observation.state`` is instead the package's own recipe state (Arm 2's pose
  change since the previous sample and the offsets of its last 3 commands from its pose, 28 values);
  ``state="commands_start"`` adds Arm 2's displacement since the trial's first sample (35). With
  ``action="command_change"`` the action is the command's change ``f[t] - f[t-1]`` (``f[-1]`` the first pose,
  as the last-command baseline takes it), with ``action="command_from_start"`` the command minus the trial's
  first pose (:mod:`~dlfd_lightning.apps.lerobot.actions` turns chunks of either back into poses). With
  ``history`` N, ``observation.environment_state`` holds the state of the last N samples, oldest first (the
  first sample repeated before the trial starts, as the package's windows pad): a policy that sees one frame
  (ACT's ``n_obs_steps`` is 1) sees the window the package's models see. All of these are for training other
  libraries' policies on what the package's models see; the package's own reader wants the defaults;
* ``observation.images.<view>``: the frames at the videos' own size (or ``image_size``, resized as the package
  resizes its inputs), h264; ``views=[]`` exports no video (a state-only policy);
* ``observation.meta.trial`` (the d-lfd trial number), ``.arm1_command`` (field e), ``.cross_px`` (g: the red
  cross in cameras 1-6, px of the 640x480 recording), ``.target_cam3`` (h, mm) and ``.calibration`` (each
  exported view's 24 values of ``calibrationData.csv``, constant over frames).

Numbers are float64, so the package reads the kinematics back bit for bit (LeRobot's float32 would round
them); a LeRobot policy that wants float32 casts them as it loads.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np
from tqdm import tqdm

from dlfd_lightning.apps.lerobot.actions import ACTIONS, action_columns
from dlfd_lightning.core.constants import ALL_VIEWS
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.dlfd.layout import available_trials, check_trials, data_dir, read_calibration
from dlfd_lightning.data.dlfd.reader import Trial, read_trial
from dlfd_lightning.data.dlfd.sync import video_info
from dlfd_lightning.data.frames import FrameSpec, decode_frames
from dlfd_lightning.data.lerobot.layout import (
    ACTION_KEY,
    ARM1_COMMAND_KEY,
    CALIBRATION_ELEMENTS,
    CALIBRATION_KEY,
    CROSS_KEY,
    ENV_STATE_KEY,
    IMAGES_PREFIX,
    JOINT_ELEMENTS,
    POSE_ELEMENTS,
    STATE_KEY,
    TARGET_KEY,
    TRIAL_KEY,
    arm_names,
)
from dlfd_lightning.data.lerobot.writer import LeRobotWriter
from dlfd_lightning.data.state import robot_state, state_fields

__all__ = ["ACTIONS", "FPS", "ROBOT_TYPE", "STATES", "TASK", "export_dlfd"]

FPS: Final = 25
ROBOT_TYPE: Final = "davinci_psm"
TASK: Final = "needle insertion: Arm 2 moves the tissue so the needle exits at the marked point"
STATE_NAMES: Final = (
    *arm_names(2, POSE_ELEMENTS),
    *arm_names(2, JOINT_ELEMENTS),
    *arm_names(1, POSE_ELEMENTS),
    *arm_names(1, JOINT_ELEMENTS),
)

COMMANDS_STATE: Final = state_fields(include_velocity=True, command_history=3, include_pose=False)
"""``state="commands"``: the state of configs/dlfd/best_history.yaml (velocity, 3 command offsets)."""
COMMANDS_START_STATE: Final = (*COMMANDS_STATE, ("arm2_displacement", 7))
"""``state="commands_start"``: that state and Arm 2's pose minus its pose at the trial's first sample."""
STATE_FIELDS: Final = {"commands": COMMANDS_STATE, "commands_start": COMMANDS_START_STATE}
STATES: Final = ("robot", *STATE_FIELDS)


def _field_names(fields: Sequence[tuple[str, int]]) -> tuple[str, ...]:
    """``arm2_velocity.qx`` .., ``arm2_command_offsets1.qx`` ..: one name per element of pose-sized fields."""
    names: list[str] = []
    for field, size in fields:
        repeats = size // len(POSE_ELEMENTS)
        for k in range(repeats):
            prefix = field if repeats == 1 else f"{field}{k + 1}"
            names += [f"{prefix}.{element}" for element in POSE_ELEMENTS]
    return tuple(names)


ACTION_INFIXES: Final = {"command": "cmd.", "command_change": "cmd_change.", "command_from_start": "cmd_from_start."}


def _features(
    views: Sequence[str], size: tuple[int, int], state: str, action: str, history: int | None
) -> dict[str, dict[str, Any]]:
    def vector(names: Sequence[str]) -> dict[str, Any]:
        return {"dtype": "float64", "shape": [len(names)], "names": list(names)}

    state_names = STATE_NAMES if state == "robot" else _field_names(STATE_FIELDS[state])
    features = {
        STATE_KEY: vector(state_names),
        ACTION_KEY: vector(arm_names(2, POSE_ELEMENTS, ACTION_INFIXES[action])),
        **{IMAGES_PREFIX + v: {"dtype": "video", "shape": [size[0], size[1], 3], "names": None} for v in views},
        TRIAL_KEY: {"dtype": "int64", "shape": [1], "names": None},
        ARM1_COMMAND_KEY: vector(arm_names(1, POSE_ELEMENTS, "cmd.")),
        CROSS_KEY: vector([f"cam{c}.{axis}_px" for c in range(1, 7) for axis in ("x", "y")]),
        TARGET_KEY: vector(["target.x_mm", "target.y_mm", "target.z_mm"]),
    }
    if views:
        features[CALIBRATION_KEY] = vector([f"{v}.{element}" for v in views for element in CALIBRATION_ELEMENTS])
    if history is not None:  # oldest first: t-N+1 .. t
        names = [f"t-{history - 1 - k}.{name}" for k in range(history) for name in state_names]
        features[ENV_STATE_KEY] = vector(names)
    return features


def _state_and_action(trial: Trial, state: str, action: str) -> tuple[np.ndarray, np.ndarray]:
    """(N, 26, 28 or 35) the trial's ``observation.state`` and (N, 7) its ``action`` columns."""
    if state == "robot":
        observed = np.concatenate([trial.arm2_pose, trial.arm2_joints, trial.arm1_pose, trial.arm1_joints], axis=1)
    else:
        observed = robot_state(trial, STATE_FIELDS[state])  # (N, 28 or 35)
    return observed, action_columns(trial.arm2_pose, trial.arm2_next, action)


def state_history(observed: np.ndarray, history: int) -> np.ndarray:
    """(N, history * D) each sample's state and the ``history - 1`` before it, oldest first, flattened.

    Before the trial's first sample the first is repeated, as the package's windows pad: nothing after t.
    """
    rows = np.arange(len(observed))[:, None] + np.arange(1 - history, 1)  # (N, history)
    return observed[np.maximum(rows, 0)].reshape(len(observed), -1)


def _frames(trial: Trial, view: str, size: tuple[int, int]) -> Iterator[np.ndarray]:
    """The trial's synchronised frames of ``view`` at ``size`` (height, width), (H, W, 3) uint8 RGB each."""
    frames = decode_frames(trial.videos[view], trial.frame_index, FrameSpec(image_size=size))  # (N, 3, H, W)
    for frame in frames:
        yield frame.transpose(1, 2, 0)


def _check_options(image_size: tuple[int, int] | None, state: str, action: str, history: int | None) -> None:
    """Refuse an unknown state or action, a history under 1, or an image size h264 cannot hold (DatasetError)."""
    if state not in STATES or action not in ACTIONS:
        raise DatasetError(
            f"state must be one of {list(STATES)} and action one of {list(ACTIONS)}, got {state!r}, {action!r}"
        )
    if history is not None and history < 1:
        raise DatasetError(f"history must be at least 1 sample, got {history}")
    if image_size is not None and (len(image_size) != 2 or any(s <= 0 or s % 2 for s in image_size)):
        raise DatasetError(f"image_size must be (height, width), both positive and even for h264, got {image_size}")


def _check_size(trial: Trial, views: Sequence[str], native: tuple[int, int]) -> None:
    """Refuse a trial whose videos are not of the first trial's (height, width): one size per feature."""
    for view in views:
        if video_info(trial.videos[view])[2] != native:
            raise DatasetError(f"{trial.videos[view]}: its frames are not {native[1]}x{native[0]} px as the others")


def _frame_sizes(
    first: Trial, views: Sequence[str], image_size: tuple[int, int] | None
) -> tuple[tuple[int, int], tuple[int, int]]:
    """The videos' own (height, width) and the exported one; (0, 0) for an export without views."""
    native = video_info(first.videos[views[0]])[2] if views else (0, 0)
    size = (int(image_size[0]), int(image_size[1])) if image_size is not None else native
    if size[0] % 2 or size[1] % 2:
        raise DatasetError(f"{first.videos[views[0]]}: {size[1]}x{size[0]} px; h264 in yuv420p needs even sizes")
    return native, size


def _columns(
    trial: Trial, number: int, state: str, action: str, calibration: np.ndarray, history: int | None
) -> dict[str, np.ndarray]:
    """The trial's (N, size) row features; ``calibration`` (V * 24,) is repeated on every frame (none: no views)."""
    n = trial.num_samples
    observed, command = _state_and_action(trial, state, action)
    columns = {
        STATE_KEY: observed,
        ACTION_KEY: command,
        TRIAL_KEY: np.full((n, 1), number),
        ARM1_COMMAND_KEY: trial.arm1_next,
        CROSS_KEY: trial.cross_px.reshape(n, 12),
        TARGET_KEY: trial.target_cam3,
    }
    if calibration.size:
        columns[CALIBRATION_KEY] = np.tile(calibration, (n, 1))
    if history is not None:
        columns[ENV_STATE_KEY] = state_history(observed, history)
    return columns


def export_dlfd(
    root: str | Path,
    out: str | Path,
    views: Sequence[str] | None = None,
    trials: Sequence[int] | None = None,
    sync: str = "auto",
    image_size: tuple[int, int] | None = None,
    state: str = "robot",
    action: str = "command",
    history: int | None = None,
    progress: bool = True,
) -> Path:
    """Write the trials of a d-lfd folder as a LeRobotDataset v3.0 at ``out`` (see the module's docstring).

    Args:
        root: The d-lfd root (the folder that holds ``Data/``).
        out: The dataset folder to create; it must not exist. Nothing is left there if the export fails.
        views: Camera views to export (default: every view the first trial has a video of; ``[]``: none).
        trials: Trials to export, one episode each in this order (default: all).
        sync: Where the video sync offsets come from (see :func:`~dlfd_lightning.data.dlfd.sync.resolve_sync`).
        image_size: (height, width) to resize the frames to, both even (h264 in yuv420p); default the videos'
            own size. A policy trained on the export then sees the frames the package's models see.
        state: ``robot`` (both arms' poses and joints), ``commands`` (the package's recipe state) or
            ``commands_start`` (that and Arm 2's displacement since the trial's first sample).
        action: ``command`` (Arm 2's commanded pose), ``command_change`` (its change since the last one) or
            ``command_from_start`` (the command minus the trial's first pose).
        history: Samples of the state in ``observation.environment_state`` (default: no such feature).
        progress: Show a progress bar.

    Returns:
        ``out``.

    Raises:
        DatasetError: For a bad root, trial or view, videos of odd or unequal size, an existing ``out``, an
            ``image_size`` that is not two positive even numbers, an unknown state or action, or a history under 1.
    """
    _check_options(image_size, state, action, history)
    numbers = list(trials) if trials is not None else available_trials(root)
    check_trials(root, numbers)
    if not numbers:
        raise DatasetError(f"{root}: no trials to export")
    if views is None:
        folder = data_dir(root) / str(numbers[0])
        views = [v for v in ALL_VIEWS if (folder / f"{v}.mp4").is_file()]
    views = list(views)
    first = read_trial(root, numbers[0], views, sync=sync)
    native, size = _frame_sizes(first, views, image_size)
    calibration = read_calibration(root, views).reshape(-1) if views else np.zeros(0)  # (V * 24,)
    writer = LeRobotWriter(out, FPS, _features(views, size, state, action, history), TASK, ROBOT_TYPE)
    try:
        for number in tqdm(numbers, desc=f"export {Path(out).name}", unit="trial", disable=not progress):
            trial = first if number == numbers[0] else read_trial(root, number, views, sync=sync)
            _check_size(trial, views, native)
            frames = {IMAGES_PREFIX + v: _frames(trial, v, size) for v in views}
            writer.add_episode(_columns(trial, number, state, action, calibration, history), frames)
    except BaseException:
        writer.abort()
        raise
    return writer.finalize()
