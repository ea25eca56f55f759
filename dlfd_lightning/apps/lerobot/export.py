"""Export a d-lfd folder (the real release or synthetic data) as a LeRobotDataset v3.0: one episode per trial.

Per frame (one per robot sample, the synchronised video frames):

* ``observation.state`` (26): Arm 2's pose (qx, qy, qz, qw, x_mm, y_mm, z_mm) and 6 joints, then Arm 1's, each
  element named ``arm2.qx`` .. ``arm1.joint6`` (the names of LeRobot's own export of the shared fixture);
* ``action`` (7): Arm 2's commanded pose, field f of Data.mat (``arm2.cmd.qx`` ..): the learning target;

  with ``state="commands"``, ``observation.state`` is instead the package's own recipe state (Arm 2's pose
  change since the previous sample and the offsets of its last 3 commands from its pose, 28 values), and with
  ``action="command_change"`` the action is the command's change ``f[t] - f[t-1]`` (``f[-1]`` the first pose,
  as the last-command baseline takes it). A chunk of changes is summed onto the last command sent. Both are for
  training other libraries' policies on what the package's models see; the package's own reader wants the
  defaults;
* ``observation.images.<view>``: the frames at the videos' own size (or ``image_size``, resized as the package
  resizes its inputs), h264;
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
    IMAGES_PREFIX,
    JOINT_ELEMENTS,
    POSE_ELEMENTS,
    STATE_KEY,
    TARGET_KEY,
    TRIAL_KEY,
    arm_names,
)
from dlfd_lightning.data.lerobot.writer import LeRobotWriter
from dlfd_lightning.data.state import last_commands, robot_state, state_fields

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
STATES: Final = ("robot", "commands")
ACTIONS: Final = ("command", "command_change")


def _field_names(fields: Sequence[tuple[str, int]]) -> tuple[str, ...]:
    """``arm2_velocity.qx`` .., ``arm2_command_offsets1.qx`` ..: one name per element of pose-sized fields."""
    names: list[str] = []
    for field, size in fields:
        repeats = size // len(POSE_ELEMENTS)
        for k in range(repeats):
            prefix = field if repeats == 1 else f"{field}{k + 1}"
            names += [f"{prefix}.{element}" for element in POSE_ELEMENTS]
    return tuple(names)


def _features(views: Sequence[str], size: tuple[int, int], state: str, action: str) -> dict[str, dict[str, Any]]:
    def vector(names: Sequence[str]) -> dict[str, Any]:
        return {"dtype": "float64", "shape": [len(names)], "names": list(names)}

    infix = "cmd_change." if action == "command_change" else "cmd."
    features = {
        STATE_KEY: vector(STATE_NAMES if state == "robot" else _field_names(COMMANDS_STATE)),
        ACTION_KEY: vector(arm_names(2, POSE_ELEMENTS, infix)),
        **{IMAGES_PREFIX + v: {"dtype": "video", "shape": [size[0], size[1], 3], "names": None} for v in views},
        TRIAL_KEY: {"dtype": "int64", "shape": [1], "names": None},
        ARM1_COMMAND_KEY: vector(arm_names(1, POSE_ELEMENTS, "cmd.")),
        CROSS_KEY: vector([f"cam{c}.{axis}_px" for c in range(1, 7) for axis in ("x", "y")]),
        TARGET_KEY: vector(["target.x_mm", "target.y_mm", "target.z_mm"]),
        CALIBRATION_KEY: vector([f"{v}.{element}" for v in views for element in CALIBRATION_ELEMENTS]),
    }
    return features


def _state_and_action(trial: Trial, state: str, action: str) -> tuple[np.ndarray, np.ndarray]:
    """(N, 26 or 28) the trial's ``observation.state`` and (N, 7) its ``action`` columns."""
    if state == "robot":
        observed = np.concatenate([trial.arm2_pose, trial.arm2_joints, trial.arm1_pose, trial.arm1_joints], axis=1)
    else:
        observed = robot_state(trial, COMMANDS_STATE)  # (N, 28)
    command = trial.arm2_next
    if action == "command_change":
        command = command - last_commands(trial.arm2_pose, trial.arm2_next)  # f[t] - f[t-1]
    return observed, command


def _frames(trial: Trial, view: str, size: tuple[int, int]) -> Iterator[np.ndarray]:
    """The trial's synchronised frames of ``view`` at ``size`` (height, width), (H, W, 3) uint8 RGB each."""
    frames = decode_frames(trial.videos[view], trial.frame_index, FrameSpec(image_size=size))  # (N, 3, H, W)
    for frame in frames:
        yield frame.transpose(1, 2, 0)


def _check_options(image_size: tuple[int, int] | None, state: str, action: str) -> None:
    """Refuse an unknown state or action, or an image size h264 cannot hold (DatasetError: the CLI prints it)."""
    if state not in STATES or action not in ACTIONS:
        raise DatasetError(
            f"state must be one of {list(STATES)} and action one of {list(ACTIONS)}, got {state!r}, {action!r}"
        )
    if image_size is not None and (len(image_size) != 2 or any(s <= 0 or s % 2 for s in image_size)):
        raise DatasetError(f"image_size must be (height, width), both positive and even for h264, got {image_size}")


def _check_size(trial: Trial, views: Sequence[str], native: tuple[int, int]) -> None:
    """Refuse a trial whose videos are not of the first trial's (height, width): one size per feature."""
    for view in views:
        if video_info(trial.videos[view])[2] != native:
            raise DatasetError(f"{trial.videos[view]}: its frames are not {native[1]}x{native[0]} px as the others")


def _columns(trial: Trial, number: int, state: str, action: str, calibration: np.ndarray) -> dict[str, np.ndarray]:
    """The trial's (N, size) row features; ``calibration`` (V * 24,) is repeated on every frame."""
    n = trial.num_samples
    observed, command = _state_and_action(trial, state, action)
    return {
        STATE_KEY: observed,
        ACTION_KEY: command,
        TRIAL_KEY: np.full((n, 1), number),
        ARM1_COMMAND_KEY: trial.arm1_next,
        CROSS_KEY: trial.cross_px.reshape(n, 12),
        TARGET_KEY: trial.target_cam3,
        CALIBRATION_KEY: np.tile(calibration, (n, 1)),
    }


def export_dlfd(
    root: str | Path,
    out: str | Path,
    views: Sequence[str] | None = None,
    trials: Sequence[int] | None = None,
    sync: str = "auto",
    image_size: tuple[int, int] | None = None,
    state: str = "robot",
    action: str = "command",
    progress: bool = True,
) -> Path:
    """Write the trials of a d-lfd folder as a LeRobotDataset v3.0 at ``out`` (see the module's docstring).

    Args:
        root: The d-lfd root (the folder that holds ``Data/``).
        out: The dataset folder to create; it must not exist. Nothing is left there if the export fails.
        views: Camera views to export (default: every view the first trial has a video of).
        trials: Trials to export, one episode each in this order (default: all).
        sync: Where the video sync offsets come from (see :func:`~dlfd_lightning.data.dlfd.sync.resolve_sync`).
        image_size: (height, width) to resize the frames to, both even (h264 in yuv420p); default the videos'
            own size. A policy trained on the export then sees the frames the package's models see.
        state: ``robot`` (both arms' poses and joints) or ``commands`` (the package's recipe state).
        action: ``command`` (Arm 2's commanded pose) or ``command_change`` (its change since the last one).
        progress: Show a progress bar.

    Returns:
        ``out``.

    Raises:
        DatasetError: For a bad root, trial or view, videos of odd or unequal size, an existing ``out``, an
            ``image_size`` that is not two positive even numbers, or an unknown state or action.
    """
    _check_options(image_size, state, action)
    numbers = list(trials) if trials is not None else available_trials(root)
    check_trials(root, numbers)
    if not numbers:
        raise DatasetError(f"{root}: no trials to export")
    if views is None:
        folder = data_dir(root) / str(numbers[0])
        views = [v for v in ALL_VIEWS if (folder / f"{v}.mp4").is_file()]
    views = list(views)
    first = read_trial(root, numbers[0], views, sync=sync)
    native = video_info(first.videos[views[0]])[2]  # (height, width)
    size = (int(image_size[0]), int(image_size[1])) if image_size is not None else native
    if size[0] % 2 or size[1] % 2:
        raise DatasetError(f"{first.videos[views[0]]}: {size[1]}x{size[0]} px; h264 in yuv420p needs even sizes")
    calibration = read_calibration(root, views).reshape(-1)  # (V * 24,)
    writer = LeRobotWriter(out, FPS, _features(views, size, state, action), TASK, ROBOT_TYPE)
    try:
        for number in tqdm(numbers, desc=f"export {Path(out).name}", unit="trial", disable=not progress):
            trial = first if number == numbers[0] else read_trial(root, number, views, sync=sync)
            _check_size(trial, views, native)
            frames = {IMAGES_PREFIX + v: _frames(trial, v, size) for v in views}
            writer.add_episode(_columns(trial, number, state, action, calibration), frames)
    except BaseException:
        writer.abort()
        raise
    return writer.finalize()
