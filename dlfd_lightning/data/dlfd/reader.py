"""Reader for the d-lfd needle-insertion layout (the real release, or data written by the synthetic generator).

A root folder holds ``Data/<n>/Data.mat`` (robot data), ``Data/<n>/<view>.mp4`` (one video per camera),
``Data/calibrationData.csv`` and ``Data/DatasetSize.csv``; see FORMAT.md of the dataset. :func:`read_trial`
turns one trial into a :class:`Trial` of plain arrays in physical units, checked on the way in; every problem
raises :class:`~dlfd_lightning.core.errors.DatasetError` naming the file and what is wrong. The checks of the
folder layout live in :mod:`~dlfd_lightning.data.dlfd.layout`, the sync rule in
:mod:`~dlfd_lightning.data.dlfd.sync`, the poses in :mod:`~dlfd_lightning.data.poses`; all are imported from here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dlfd_lightning.core.constants import ALL_VIEWS, G_FRAME_SIZE
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.optional import require
from dlfd_lightning.data.dlfd.layout import (
    _ranges,
    available_trials,
    check_trials,
    check_views,
    data_dir,
    read_calibration,
    read_dataset_sizes,
)
from dlfd_lightning.data.dlfd.sync import (
    SYNC_COVERAGE,
    SyncSource,
    common_frame_count,
    packaged_sync_offsets,
    read_sync_offsets,
    resolve_sync,
    sync_frame_indices,
    video_info,
)
from dlfd_lightning.data.poses import align_quaternions, continuous_quaternions, pose_from_matrices

# with the names of the layout, pose and sync modules it reads with, which are imported from here
__all__ = [
    "FIELDS",
    "FIELD_SHAPES",
    "KINEMATICS",
    "SyncSource",
    "Trial",
    "_ranges",
    "align_quaternions",
    "available_trials",
    "check_trials",
    "check_views",
    "continuous_quaternions",
    "cross_position",
    "data_dir",
    "packaged_sync_offsets",
    "pose_from_matrices",
    "read_calibration",
    "read_dataset_sizes",
    "read_sync_offsets",
    "read_trial",
    "resolve_sync",
    "sync_frame_indices",
    "video_info",
]

KINEMATICS = (
    "arm1_joints",
    "arm2_joints",
    "arm1_pose",
    "arm2_pose",
    "arm1_next",
    "arm2_next",
    "cross_px",
    "target_cam3",
)
"""The per-sample arrays of a :class:`Trial`: what a reader of another layout must give back unchanged."""
FIELDS = ("a", "b", "c", "d", "e", "f", "g", "h")
"""The fields of every sample of ``Data.mat``, in order (see FORMAT.md of the dataset)."""
FIELD_SHAPES: Mapping[str, tuple[int, ...]] = {
    "a": (6, 1),
    "b": (6, 1),
    "c": (4, 4),
    "d": (4, 4),
    "e": (4, 4),
    "f": (4, 4),
    "g": (6, 2),  # at least 6 rows; the release sometimes repeats the last row up to 9 rows
    "h": (1, 3),
}


@dataclass(frozen=True)
class Trial:
    """One demonstration, aligned sample by sample.

    Poses are 7-vectors: unit quaternion (x, y, z, w), sign continuous within the trial, then position in mm.
    The ``next`` poses are the commanded set-points about one sample ahead (fields e, f); their quaternion
    sign is matched to the current pose of the same sample so that differences are small.

    Attributes:
        number: trial number n of ``Data/<n>``.
        arm1_joints: (N, 6) joint positions of Arm 1 (rad; joint 3 in m).
        arm2_joints: (N, 6) joint positions of Arm 2.
        arm1_pose: (N, 7) pose of Arm 1 at t (field c).
        arm2_pose: (N, 7) pose of Arm 2 at t (field d).
        arm1_next: (N, 7) commanded pose of Arm 1 (field e).
        arm2_next: (N, 7) commanded pose of Arm 2 (field f): the learning target.
        cross_px: (N, 6, 2) red-cross pixel position in cameras 1..6 at the original ~640x480 resolution.
        target_cam3: (N, 3) 3-D target position w.r.t. camera 3 (P2 left), mm.
        frame_index: (N,) video frame shown at each sample (the sync rule).
        videos: view name -> video path, for the views that were asked for.
        num_frames: frames in each video (equal across views).
        start_s: second of the video at which robot logging starts.
    """

    number: int
    arm1_joints: np.ndarray
    arm2_joints: np.ndarray
    arm1_pose: np.ndarray
    arm2_pose: np.ndarray
    arm1_next: np.ndarray
    arm2_next: np.ndarray
    cross_px: np.ndarray
    target_cam3: np.ndarray
    frame_index: np.ndarray
    videos: Mapping[str, Path] = field(default_factory=dict)
    num_frames: int = 0
    start_s: float = 0.0

    @property
    def num_samples(self) -> int:
        """Number of robot samples N."""
        return int(self.arm2_pose.shape[0])


def _check_sample_count(root: str | Path, trial: int, n: int, sizes: Sequence[int] | None, mat_path: Path) -> None:
    """Refuse a trial whose ``n`` samples are not the count ``DatasetSize.csv`` lists (None: no file, no check)."""
    if sizes is not None and trial > len(sizes):
        raise DatasetError(
            f"{data_dir(root) / 'DatasetSize.csv'}: lists the sample counts of {len(sizes)} trials, but trial "
            f"{trial} exists; give one count per trial (trial 1 first), or remove the file to skip the check"
        )
    if sizes is not None and sizes[trial - 1] != n:
        raise DatasetError(
            f"{mat_path}: holds {n} samples but DatasetSize.csv says trial {trial} has {sizes[trial - 1]}"
        )


def _sync_videos(
    root: str | Path, trial: int, views: Sequence[str], sync: SyncSource, n: int
) -> tuple[dict[str, Path], np.ndarray, int, float]:
    """The trial's checked videos of ``views``, the (n,) frame index of each sample, the frame count, the start s.

    Raises:
        DatasetError: If a video is missing, the sync offsets lack the trial, or the videos cannot cover its samples.
    """
    check_views(root, trial, views)
    videos = {v: data_dir(root) / str(trial) / f"{v}.mp4" for v in views}
    num_frames, fps = common_frame_count(videos)
    offsets = resolve_sync(root, sync)
    if offsets is None:
        start_s = (num_frames - n) / fps
    elif trial not in offsets:
        raise DatasetError(f"the sync offsets have no entry for trial {trial}")
    else:
        start_s = offsets[trial]
    frames_after_start = num_frames - start_s * fps
    if start_s < 0 or frames_after_start < SYNC_COVERAGE * n:
        raise DatasetError(
            f"{videos[views[0]]}: {num_frames} frames at {fps:g} fps leave {frames_after_start:.1f} frames "
            f"after the sync start {start_s:g} s, but the trial logs {n} samples at about one per frame"
        )
    return videos, sync_frame_indices(n, num_frames, fps, start_s), num_frames, start_s


def read_trial(
    root: str | Path,
    trial: int,
    views: Sequence[str] = (),
    sync: SyncSource = "auto",
    sizes: Sequence[int] | None = None,
) -> Trial:
    """Read and check one trial.

    Args:
        root: dataset root (the folder that holds ``Data/``).
        trial: trial number.
        views: camera views whose videos are synced and checked; none reads the robot data alone.
        sync: where the per-trial video offsets come from (see :func:`resolve_sync`).
        sizes: expected sample counts (``DatasetSize.csv``); read from the root when None.

    Returns:
        The trial in physical units, with the frame index of every sample.
    """
    check_trials(root, [trial])
    mat_path = data_dir(root) / str(trial) / "Data.mat"
    fields = _read_cells(mat_path)
    n = fields["d"].shape[0]
    _check_sample_count(root, trial, n, read_dataset_sizes(root) if sizes is None else sizes, mat_path)
    arm1_pose = pose_from_matrices(fields["c"], mat_path, "c")
    arm2_pose = pose_from_matrices(fields["d"], mat_path, "d")
    arm1_next = align_quaternions(pose_from_matrices(fields["e"], mat_path, "e"), arm1_pose)
    arm2_next = align_quaternions(pose_from_matrices(fields["f"], mat_path, "f"), arm2_pose)

    videos: dict[str, Path] = {}
    frame_index = np.zeros(n, dtype=np.int64)
    num_frames, start_s = 0, 0.0
    if views:
        videos, frame_index, num_frames, start_s = _sync_videos(root, trial, views, sync, n)
    return Trial(
        number=trial,
        arm1_joints=fields["a"][:, :, 0],
        arm2_joints=fields["b"][:, :, 0],
        arm1_pose=arm1_pose,
        arm2_pose=arm2_pose,
        arm1_next=arm1_next,
        arm2_next=arm2_next,
        cross_px=fields["g"],
        target_cam3=fields["h"][:, 0, :],
        frame_index=frame_index,
        videos=videos,
        num_frames=num_frames,
        start_s=start_s,
    )


def _read_cells(path: Path) -> dict[str, np.ndarray]:
    """Stack the fields a..h of the 1 x N cell array ``Data`` into arrays of shape (N, *field_shape)."""
    scipy_io = require("scipy.io", f"reading {path}")  # the one scipy use of the runtime install: a replay
    try:
        mat = scipy_io.loadmat(str(path))
    except Exception as err:  # scipy raises several types for a damaged file
        raise DatasetError(f"{path}: not a readable MATLAB 5 MAT file ({err})") from err
    cells = mat.get("Data")
    if cells is None or cells.dtype != object or cells.ndim != 2 or cells.shape[0] != 1 or cells.shape[1] < 1:
        shape = None if cells is None else cells.shape
        raise DatasetError(f"{path}: expected a variable 'Data' that is a 1 x N cell array, found {shape}")
    stacked: dict[str, list[np.ndarray]] = {name: [] for name in FIELDS}
    for k in range(cells.shape[1]):
        cell = cells[0, k]
        if cell.dtype != object or cell.size != len(FIELDS):
            raise DatasetError(f"{path}: sample {k + 1} is not a 1 x 8 cell {{a, ..., h}}")
        for name, value in zip(FIELDS, cell.ravel(), strict=True):
            value = np.asarray(value, dtype=np.float64)
            want = FIELD_SHAPES[name]
            if name == "g" and value.ndim == 2 and value.shape[0] >= 6 and value.shape[1] == 2:
                value = value[:6]  # extra rows repeat the last camera's row
            if value.shape != want:
                raise DatasetError(f"{path}: field {name} of sample {k + 1} has shape {value.shape}, expected {want}")
            if not np.isfinite(value).all():
                raise DatasetError(f"{path}: field {name} of sample {k + 1} holds NaN or inf")
            stacked[name].append(value)
    return {name: np.stack(values) for name, values in stacked.items()}


def cross_position(trial: Trial, views: Sequence[str]) -> np.ndarray:
    """The red cross in each view at every sample, as image coordinates x and y in [-1, 1].

    g holds pixel positions in the original ~640x480 recording; dividing by that size makes them
    independent of the video's resolution and of the size frames are resized to.

    A view that is not one of d-lfd's six cameras (another LeRobotDataset's) has no track: zeros, the image's
    centre.

    Returns:
        (N, V, 2) float32: x (left to right) then y (top to bottom), -1 and 1 at the image borders.
    """
    out = np.zeros((trial.num_samples, len(views), 2), dtype=np.float32)  # (N, V, 2)
    for k, view in enumerate(views):
        if view in ALL_VIEWS:
            out[:, k] = trial.cross_px[:, ALL_VIEWS.index(view)] / np.array(G_FRAME_SIZE) * 2.0 - 1.0
    return out
