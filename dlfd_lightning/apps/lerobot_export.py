"""Export a d-lfd folder (the real release or synthetic data) as a LeRobotDataset v3.0: one episode per trial.

Per frame (one per robot sample, the synchronised video frames):

* ``observation.state`` (26): Arm 2's pose (qx, qy, qz, qw, x_mm, y_mm, z_mm) and 6 joints, then Arm 1's, each
  element named ``arm2.qx`` .. ``arm1.joint6`` (the names of LeRobot's own export of the shared fixture);
* ``action`` (7): Arm 2's commanded pose, field f of Data.mat (``arm2.cmd.qx`` ..): the learning target;
* ``observation.images.<view>``: the frames at the videos' own size, h264;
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
from dlfd_lightning.data.frames import FrameSpec, decode_frames
from dlfd_lightning.data.layout import available_trials, check_trials, data_dir, read_calibration
from dlfd_lightning.data.lerobot_layout import (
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
from dlfd_lightning.data.lerobot_writer import LeRobotWriter
from dlfd_lightning.data.reader import Trial, read_trial
from dlfd_lightning.data.sync import video_info

__all__ = ["FPS", "ROBOT_TYPE", "TASK", "export_dlfd"]

FPS: Final = 25
ROBOT_TYPE: Final = "davinci_psm"
TASK: Final = "needle insertion: Arm 2 moves the tissue so the needle exits at the marked point"
STATE_NAMES: Final = (
    *arm_names(2, POSE_ELEMENTS),
    *arm_names(2, JOINT_ELEMENTS),
    *arm_names(1, POSE_ELEMENTS),
    *arm_names(1, JOINT_ELEMENTS),
)


def _features(views: Sequence[str], size: tuple[int, int]) -> dict[str, dict[str, Any]]:
    def vector(names: Sequence[str]) -> dict[str, Any]:
        return {"dtype": "float64", "shape": [len(names)], "names": list(names)}

    features = {
        STATE_KEY: vector(STATE_NAMES),
        ACTION_KEY: vector(arm_names(2, POSE_ELEMENTS, "cmd.")),
        **{IMAGES_PREFIX + v: {"dtype": "video", "shape": [size[0], size[1], 3], "names": None} for v in views},
        TRIAL_KEY: {"dtype": "int64", "shape": [1], "names": None},
        ARM1_COMMAND_KEY: vector(arm_names(1, POSE_ELEMENTS, "cmd.")),
        CROSS_KEY: vector([f"cam{c}.{axis}_px" for c in range(1, 7) for axis in ("x", "y")]),
        TARGET_KEY: vector(["target.x_mm", "target.y_mm", "target.z_mm"]),
        CALIBRATION_KEY: vector([f"{v}.{element}" for v in views for element in CALIBRATION_ELEMENTS]),
    }
    return features


def _frames(trial: Trial, view: str, size: tuple[int, int]) -> Iterator[np.ndarray]:
    """The trial's synchronised frames of ``view`` at the video's own size, (H, W, 3) uint8 RGB each."""
    frames = decode_frames(trial.videos[view], trial.frame_index, FrameSpec(image_size=size))  # (N, 3, H, W)
    for frame in frames:
        yield frame.transpose(1, 2, 0)


def export_dlfd(
    root: str | Path,
    out: str | Path,
    views: Sequence[str] | None = None,
    trials: Sequence[int] | None = None,
    sync: str = "auto",
    progress: bool = True,
) -> Path:
    """Write the trials of a d-lfd folder as a LeRobotDataset v3.0 at ``out`` (see the module's docstring).

    Args:
        root: The d-lfd root (the folder that holds ``Data/``).
        out: The dataset folder to create; it must not exist. Nothing is left there if the export fails.
        views: Camera views to export (default: every view the first trial has a video of).
        trials: Trials to export, one episode each in this order (default: all).
        sync: Where the video sync offsets come from (see :func:`~dlfd_lightning.data.sync.resolve_sync`).
        progress: Show a progress bar.

    Returns:
        ``out``.

    Raises:
        DatasetError: For a bad root, trial or view, videos of odd or unequal size, or an existing ``out``.
    """
    numbers = list(trials) if trials is not None else available_trials(root)
    check_trials(root, numbers)
    if not numbers:
        raise DatasetError(f"{root}: no trials to export")
    if views is None:
        folder = data_dir(root) / str(numbers[0])
        views = [v for v in ALL_VIEWS if (folder / f"{v}.mp4").is_file()]
    views = list(views)
    first = read_trial(root, numbers[0], views, sync=sync)
    size = video_info(first.videos[views[0]])[2]  # (height, width)
    if size[0] % 2 or size[1] % 2:
        raise DatasetError(f"{first.videos[views[0]]}: {size[1]}x{size[0]} px; h264 in yuv420p needs even sizes")
    calibration = read_calibration(root, views).reshape(-1)  # (V * 24,)
    writer = LeRobotWriter(out, FPS, _features(views, size), TASK, ROBOT_TYPE)
    try:
        for number in tqdm(numbers, desc=f"export {Path(out).name}", unit="trial", disable=not progress):
            trial = first if number == numbers[0] else read_trial(root, number, views, sync=sync)
            for view in views:
                if video_info(trial.videos[view])[2] != size:
                    raise DatasetError(f"{trial.videos[view]}: its frames are not {size[1]}x{size[0]} px as the others")
            n = trial.num_samples
            columns = {
                STATE_KEY: np.concatenate(
                    [trial.arm2_pose, trial.arm2_joints, trial.arm1_pose, trial.arm1_joints], axis=1
                ),  # (N, 26)
                ACTION_KEY: trial.arm2_next,
                TRIAL_KEY: np.full((n, 1), number),
                ARM1_COMMAND_KEY: trial.arm1_next,
                CROSS_KEY: trial.cross_px.reshape(n, 12),
                TARGET_KEY: trial.target_cam3,
                CALIBRATION_KEY: np.tile(calibration, (n, 1)),
            }
            frames = {IMAGES_PREFIX + v: _frames(trial, v, size) for v in views}
            writer.add_episode(columns, frames)
    except BaseException:
        writer.abort()
        raise
    return writer.finalize()
