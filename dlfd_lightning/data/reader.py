"""Reader for the d-lfd needle-insertion layout (the real release, or data written by the synthetic generator).

A root folder holds ``Data/<n>/Data.mat`` (robot data), ``Data/<n>/<view>.mp4`` (one video per camera),
``Data/calibrationData.csv`` and ``Data/DatasetSize.csv``; see FORMAT.md of the dataset. :func:`read_trial`
turns one trial into a :class:`Trial` of plain arrays in physical units, checked on the way in; every problem
raises :class:`~dlfd_lightning.core.errors.DatasetError` naming the file and what is wrong.
"""

from __future__ import annotations

import csv
import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import scipy.io
from scipy.spatial.transform import Rotation

from dlfd_lightning.core.constants import ALL_VIEWS, CAMERA_PAIRS, G_FRAME_SIZE
from dlfd_lightning.core.errors import DatasetError

FPS_TOLERANCE = 0.01
ORTHONORMAL_TOLERANCE = 1e-3  # the release stores rotations to about 8 digits; 1e-3 catches real corruption
SYNC_COVERAGE = 0.9  # logging may outrun the video by a few frames (real trials: up to 3%), not by 10%
FIELDS = ("a", "b", "c", "d", "e", "f", "g", "h")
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

SyncSource = str | Path | Mapping[int, float]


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


def data_dir(root: str | Path) -> Path:
    """Return ``root/Data`` after checking that it exists."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(
            f"dataset root {str(root)!r} does not exist; give the folder that holds Data/ "
            "(e.g. --data.source.root ../shared/d-lfd) or write synthetic data with `python -m dlfd_lightning synth`"
        )
    data = root / "Data"
    if not data.is_dir():
        raise DatasetError(f"dataset root {str(root)!r} has no Data/ folder; it is not in the d-lfd layout")
    return data


def available_trials(root: str | Path) -> list[int]:
    """Trial numbers whose ``Data/<n>/Data.mat`` exists under ``root``, sorted."""
    data = data_dir(root)
    return sorted(int(p.name) for p in data.iterdir() if p.name.isdigit() and (p / "Data.mat").is_file())


def check_trials(root: str | Path, trials: Sequence[int]) -> None:
    """Raise a :class:`DatasetError` listing every requested trial that ``root`` lacks."""
    have = set(available_trials(root))
    missing = sorted(set(trials) - have)
    if missing:
        raise DatasetError(
            f"trials {missing} are not in {str(root)!r} (it holds {_ranges(sorted(have))}); "
            "choose trials that exist, e.g. a split of the ones listed"
        )


def check_views(root: str | Path, trial: int, views: Sequence[str]) -> None:
    """Raise a :class:`DatasetError` naming the requested views whose video is missing for ``trial``."""
    unknown = [v for v in views if v not in ALL_VIEWS]
    if unknown:
        raise DatasetError(f"unknown camera views {unknown}; views are named {list(ALL_VIEWS)}")
    folder = data_dir(root) / str(trial)
    missing = [v for v in views if not (folder / f"{v}.mp4").is_file()]
    if missing:
        have = [v for v in ALL_VIEWS if (folder / f"{v}.mp4").is_file()]
        raise DatasetError(
            f"views {missing} have no video in {str(folder)!r} (it holds {have}); ask only for views it has"
        )


def read_dataset_sizes(root: str | Path) -> list[int] | None:
    """Sample counts of ``Data/DatasetSize.csv`` (one per trial, trial 1 first), or None when it is absent."""
    path = data_dir(root) / "DatasetSize.csv"
    if not path.is_file():
        return None
    try:
        values = [float(x) for x in path.read_text().replace("\n", ",").split(",") if x.strip()]
    except ValueError as err:
        raise DatasetError(f"{path}: expected one line of comma-separated sample counts ({err})") from err
    if any(v != int(v) or v <= 0 for v in values):
        raise DatasetError(f"{path}: sample counts must be positive integers, got {values}")
    return [int(v) for v in values]


def packaged_sync_offsets() -> dict[int, float]:
    """The published per-trial sync offsets of the d-lfd release.

    Logging starts when the red cross appears in the video; these are the seconds at which it does, for
    trials 1-60 of Ghalamzan et al., "Deep-LfD: Deep robot learning from demonstrations", Software Impacts
    2021 (doi 10.1016/j.simpa.2021.100087), dataset arXiv 2012.02458 (MIT licence).
    """
    text = resources.files("dlfd_lightning.data").joinpath("resources/dlfd_sync_start_s.csv").read_text()
    return _parse_offsets(text.splitlines(), "packaged dlfd_sync_start_s.csv")


def read_sync_offsets(path: str | Path) -> dict[int, float]:
    """Read a ``trial,start_s`` CSV of sync offsets."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"sync offsets file {str(path)!r} does not exist")
    return _parse_offsets(path.read_text().splitlines(), str(path))


def _parse_offsets(lines: list[str], name: str) -> dict[int, float]:
    rows = list(csv.reader(lines))
    if not rows or [c.strip() for c in rows[0]] != ["trial", "start_s"]:
        raise DatasetError(f"{name}: expected a header 'trial,start_s'")
    offsets: dict[int, float] = {}
    for i, row in enumerate(rows[1:], start=2):
        try:
            offsets[int(row[0])] = float(row[1])
        except (ValueError, IndexError) as err:
            raise DatasetError(f"{name}, line {i}: expected 'trial,start_s', got {row}") from err
    return offsets


def resolve_sync(root: str | Path, sync: SyncSource) -> dict[int, float] | None:
    """Turn a ``sync`` argument into per-trial offsets; None means 'derive from the video length'.

    Args:
        root: dataset root.
        sync: ``"auto"`` (``root/sync_start_s.csv``, which the synthetic generator and this package's copy
            of the release carry), ``"dlfd"`` (the published offsets shipped with the package),
            ``"derive"`` (logging is taken to fill the last N frames of the video at one sample per frame),
            a CSV path, or a mapping trial -> seconds.
    """
    if isinstance(sync, Mapping):
        return {int(k): float(v) for k, v in sync.items()}
    if sync == "dlfd":
        return packaged_sync_offsets()
    if sync == "derive":
        return None
    if sync == "auto":
        path = Path(root) / "sync_start_s.csv"
        if not path.is_file():
            raise DatasetError(
                f"{str(root)!r} has no sync_start_s.csv; pass sync='dlfd' for the published offsets of the "
                "d-lfd release, sync='derive' to take logging as the last N frames, or a trial,start_s CSV"
            )
        return read_sync_offsets(path)
    return read_sync_offsets(sync)


def sync_frame_indices(num_samples: int, num_frames: int, fps: float, start_s: float) -> np.ndarray:
    """Video frame of each robot sample under the d-lfd sync rule.

    Sample k goes with the frame at time ``start_s + k * (duration - start_s) / N``: the N samples are spread
    evenly from the sync start to the end of the video.

    Returns:
        (N,) int64 frame indices, non-decreasing, within [0, num_frames).
    """
    duration = num_frames / fps
    times = start_s + np.arange(num_samples) * (duration - start_s) / num_samples  # (N,)
    # the small epsilon keeps exact frame boundaries (k / fps) from flooring to the frame before
    return np.minimum(np.floor(times * fps + 1e-6).astype(np.int64), num_frames - 1)


def video_info(path: Path) -> tuple[int, float, tuple[int, int]]:
    """Frame count, frame rate and (height, width) of a video, from its container."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise DatasetError(f"{path}: OpenCV cannot open this video (missing codec or not a video file)")
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        size = (int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)))
    finally:
        cap.release()
    if count <= 0 or fps <= 0:
        raise DatasetError(f"{path}: the video reports {count} frames at {fps} fps; it is empty or truncated")
    return count, fps, size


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
    if sizes is None:
        sizes = read_dataset_sizes(root)
    if sizes is not None and trial > len(sizes):
        raise DatasetError(
            f"{data_dir(root) / 'DatasetSize.csv'}: lists the sample counts of {len(sizes)} trials, but trial "
            f"{trial} exists; give one count per trial (trial 1 first), or remove the file to skip the check"
        )
    if sizes is not None and sizes[trial - 1] != n:
        raise DatasetError(
            f"{mat_path}: holds {n} samples but DatasetSize.csv says trial {trial} has {sizes[trial - 1]}"
        )
    arm1_pose = pose_from_matrices(fields["c"], mat_path, "c")
    arm2_pose = pose_from_matrices(fields["d"], mat_path, "d")
    arm1_next = align_quaternions(pose_from_matrices(fields["e"], mat_path, "e"), arm1_pose)
    arm2_next = align_quaternions(pose_from_matrices(fields["f"], mat_path, "f"), arm2_pose)

    videos: dict[str, Path] = {}
    frame_index = np.zeros(n, dtype=np.int64)
    num_frames, start_s = 0, 0.0
    if views:
        check_views(root, trial, views)
        videos = {v: data_dir(root) / str(trial) / f"{v}.mp4" for v in views}
        num_frames, fps = _common_frame_count(videos)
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
        frame_index = sync_frame_indices(n, num_frames, fps, start_s)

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


def _common_frame_count(videos: Mapping[str, Path]) -> tuple[int, float]:
    infos = {v: video_info(p) for v, p in videos.items()}
    counts = {v: info[0] for v, info in infos.items()}
    if len(set(counts.values())) > 1:
        folder = next(iter(videos.values())).parent
        raise DatasetError(f"{folder}: the views have unequal frame counts {counts}; every view must match")
    rates = [info[1] for info in infos.values()]
    if max(rates) - min(rates) > FPS_TOLERANCE:
        raise DatasetError(f"{next(iter(videos.values())).parent}: the views have unequal frame rates {rates}")
    return next(iter(counts.values())), rates[0]


def _read_cells(path: Path) -> dict[str, np.ndarray]:
    """Stack the fields a..h of the 1 x N cell array ``Data`` into arrays of shape (N, *field_shape)."""
    try:
        mat = scipy.io.loadmat(str(path))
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


def pose_from_matrices(matrices: np.ndarray, path: Path | str = "", name: str = "") -> np.ndarray:
    """Convert (N, 4, 4) homogeneous poses (translation in m) to (N, 7) quaternion xyzw + position mm.

    The quaternion sign is made continuous along the sequence (q and -q are the same rotation; a jump
    between them would be a fake step of size 2).
    """
    rot = matrices[:, :3, :3]  # (N, 3, 3)
    err = np.abs(rot @ rot.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))  # (N,)
    det = np.linalg.det(rot)
    bad = np.flatnonzero((err > ORTHONORMAL_TOLERANCE) | (det < 0))
    if bad.size:
        k = int(bad[0])
        raise DatasetError(
            f"{path}: field {name} of sample {k + 1} is not a rotation (|R R^T - I| = {err[k]:.2g}, "
            f"det = {det[k]:.3g}); a pose needs an orthonormal 3x3 block with determinant +1"
        )
    quat = Rotation.from_matrix(rot).as_quat()  # (N, 4) x, y, z, w
    quat = continuous_quaternions(quat)
    return np.concatenate([quat, matrices[:, :3, 3] * 1000.0], axis=1)


def continuous_quaternions(quat: np.ndarray) -> np.ndarray:
    """Flip signs so that consecutive quaternions of (N, 4) lie in the same hemisphere."""
    quat = quat.copy()
    for k in range(1, len(quat)):
        if np.dot(quat[k], quat[k - 1]) < 0:
            quat[k] = -quat[k]
    return quat


def align_quaternions(pose: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Flip the quaternion of each row of (N, 7) ``pose`` into the hemisphere of ``reference``'s row."""
    pose = pose.copy()
    flip = np.einsum("nk,nk->n", pose[:, :4], reference[:, :4]) < 0  # (N,)
    pose[flip, :4] *= -1
    return pose


def cross_position(trial: Trial, views: Sequence[str]) -> np.ndarray:
    """The red cross in each view at every sample, as image coordinates x and y in [-1, 1].

    g holds pixel positions in the original ~640x480 recording; dividing by that size makes them
    independent of the video's resolution and of the size frames are resized to.

    Returns:
        (N, V, 2) float32: x (left to right) then y (top to bottom), -1 and 1 at the image borders.
    """
    pixels = trial.cross_px[:, [ALL_VIEWS.index(v) for v in views]]  # (N, V, 2)
    return (pixels / np.array(G_FRAME_SIZE) * 2.0 - 1.0).astype(np.float32)


def read_calibration(root: str | Path, views: Sequence[str]) -> np.ndarray:
    """Camera calibration of each view from ``Data/calibrationData.csv``.

    Rows 1, 3, 5 (R1_P1..P3) and 7, 9, 11 (R2_P1..P3) relate arm bases to the left camera of a pair as
    [rotation row-major (9), translation mm (3)]; the row after each, a 3x4 [R|t] row-major, is taken as
    the right camera. A view's vector is its row for Arm 1 then its row for Arm 2, both as [R (9), t (3)].

    Returns:
        (V, 24) float64, in the order of ``views``.
    """
    path = data_dir(root) / "calibrationData.csv"
    if not path.is_file():
        raise DatasetError(f"{path} is missing; the camera calibration of the views is read from it")
    try:
        rows = np.loadtxt(path, delimiter=",", ndmin=2)
    except ValueError as err:
        raise DatasetError(f"{path}: expected 12 rows of 12 comma-separated numbers ({err})") from err
    if rows.shape != (12, 12):
        raise DatasetError(f"{path}: expected 12 rows x 12 values, found {rows.shape[0]} x {rows.shape[1]}")
    if not np.isfinite(rows).all():
        raise DatasetError(f"{path}: holds NaN or inf")
    # odd rows are [R row-major (9), t (3)], even rows a 3x4 [R|t] row-major: bring both to (R, t)
    rot = np.where(
        np.arange(12)[:, None, None] % 2 == 0, rows[:, :9].reshape(12, 3, 3), rows.reshape(12, 3, 4)[:, :, :3]
    )  # (12, 3, 3)
    trans = np.where(np.arange(12)[:, None] % 2 == 0, rows[:, 9:], rows.reshape(12, 3, 4)[:, :, 3])  # (12, 3)
    deviation = np.abs(rot @ rot.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    if (deviation > 1e-2).any():  # the CSV keeps 4-5 digits, so orthonormality holds only to about 1e-3
        row = int(np.argmax(deviation))
        layout = "[R row-major, t]" if row % 2 == 0 else "3x4 [R|t] row-major"
        raise DatasetError(f"{path}: row {row + 1} ({layout}) does not hold an orthonormal rotation")
    rows = np.concatenate([rot.reshape(12, 9), trans], axis=1)  # (12, 12) all as [R, t]
    out = []
    for view in views:
        if view not in ALL_VIEWS:
            raise DatasetError(f"unknown camera view {view!r}; views are named {list(ALL_VIEWS)}")
        pair, side = view.split("_")
        row = 2 * CAMERA_PAIRS.index(pair) + (side == "right")
        out.append(np.concatenate([rows[row], rows[row + 6]]))
    return np.stack(out)


def _ranges(values: list[int]) -> str:
    """Format sorted [1, 2, 3, 7] as 'trials 1-3, 7'."""
    if not values:
        return "no trials"
    # consecutive numbers share value - position, so each run is one group
    runs = [[v for _, v in group] for _, group in itertools.groupby(enumerate(values), lambda p: p[1] - p[0])]
    return "trials " + ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else f"{r[0]}" for r in runs)
