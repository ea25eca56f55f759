"""The LeRobotDataset layout, codebase versions v3.0 and v2.1: ``meta/info.json``, the episodes, the file paths.

LeRobot's own source is the reference (``lerobot/datasets/utils.py`` and ``dataset_metadata.py``). A v3.0
dataset keeps many episodes per file::

    meta/info.json                               codebase_version, fps, features, path templates, totals
    meta/stats.json                              per feature: min, max, mean, std, count, q01 .. q99
    meta/tasks.parquet                           task_index, the task string as the index column
    meta/episodes/chunk-000/file-000.parquet     one row per episode: length, data file and index range,
                                                 each video's file and from/to timestamps, the stats
    data/chunk-000/file-000.parquet              one row per frame: the features, timestamp, frame_index,
                                                 episode_index, index, task_index
    videos/<key>/chunk-000/file-000.mp4          the episodes of one camera one after the other

and v2.1 one file per episode (``data/chunk-000/episode_000000.parquet``,
``videos/chunk-000/<key>/episode_000000.mp4``, ``meta/episodes.jsonl``, ``meta/tasks.jsonl``). This module
reads the metadata of either into :class:`LeRobotInfo` and :class:`EpisodeRef` rows; every problem raises a
:class:`~dlfd_lightning.core.errors.DatasetError` naming the file or key.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from dlfd_lightning.core.errors import DatasetError

__all__ = [
    "CODEBASE_VERSIONS",
    "DEFAULT_FEATURES",
    "INFO_PATH",
    "EpisodeRef",
    "LeRobotInfo",
    "arm_names",
    "is_lerobot_root",
    "read_episodes",
    "read_info",
    "read_parquet",
]

INFO_PATH: Final = "meta/info.json"
CODEBASE_VERSIONS: Final = ("v3.0", "v2.1")
"""The codebase versions read: v3.0 (many episodes per file), v2.1 (one file per episode)."""
DEFAULT_FEATURES: Final = ("timestamp", "frame_index", "episode_index", "index", "task_index")
"""The per-frame columns every LeRobotDataset has beside its own features."""
EPISODES_PATH_V30: Final = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
_REQUIRED_INFO: Final = ("codebase_version", "fps", "features", "data_path", "total_episodes", "total_frames")

# The feature keys and element names of d-lfd as exported (and as LeRobot's own writer wrote the shared fixture)
IMAGES_PREFIX: Final = "observation.images."
STATE_KEY: Final = "observation.state"
ENV_STATE_KEY: Final = "observation.environment_state"
ACTION_KEY: Final = "action"
TRIAL_KEY: Final = "observation.meta.trial"
ARM1_COMMAND_KEY: Final = "observation.meta.arm1_command"
CROSS_KEY: Final = "observation.meta.cross_px"
TARGET_KEY: Final = "observation.meta.target_cam3"
CALIBRATION_KEY: Final = "observation.meta.calibration"
POSE_ELEMENTS: Final = ("qx", "qy", "qz", "qw", "x_mm", "y_mm", "z_mm")
JOINT_ELEMENTS: Final = tuple(f"joint{i}" for i in range(1, 7))
CALIBRATION_ELEMENTS: Final = tuple(
    f"arm{arm}.{name}"
    for arm in (1, 2)
    for name in (*(f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)), "tx_mm", "ty_mm", "tz_mm")
)
"""A view's 24 calibration values (see :func:`~dlfd_lightning.data.dlfd.layout.read_calibration`), named."""


def arm_names(arm: int, what: Sequence[str], infix: str = "") -> tuple[str, ...]:
    """``arm2.qx`` .. (``infix="cmd."``: ``arm2.cmd.qx`` ..): the element names of one arm's quantity."""
    return tuple(f"arm{arm}.{infix}{name}" for name in what)


def is_lerobot_root(root: str | Path) -> bool:
    """Whether ``root`` holds a ``meta/info.json`` (a LeRobotDataset, of any version)."""
    return (Path(root) / INFO_PATH).is_file()


def read_parquet(path: Path, columns: Sequence[str] | None = None) -> Any:
    """A parquet file as a pyarrow Table, with a clear error for a missing, truncated or damaged file.

    Raises:
        DatasetError: Naming the file and what pyarrow found wrong, or the columns it lacks.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise DatasetError(f"{path} is missing; the dataset's metadata points at it")
    try:
        schema = pq.read_schema(path)
        missing = [c for c in columns or () if c not in schema.names]
        if missing:
            raise DatasetError(f"{path}: has no column(s) {missing} (it has {schema.names})")
        return pq.read_table(path, columns=list(columns) if columns is not None else None)
    except (pa.ArrowException, OSError) as err:
        raise DatasetError(f"{path}: not a readable parquet file, truncated or damaged ({err})") from err


@dataclass(frozen=True)
class LeRobotInfo:
    """The parts of ``meta/info.json`` a reader needs, checked.

    Attributes:
        root: The dataset folder.
        version: ``v3.0`` or ``v2.1``.
        fps: Frames per second of every episode.
        features: Feature key -> its entry (dtype, shape, names, and for videos info).
        data_path: Template of the data files' paths.
        video_path: Template of the video files' paths (None: no videos).
        chunks_size: Files (v3.0) or episodes (v2.1) per chunk folder.
        total_episodes: Episodes the dataset holds.
        total_frames: Frames of all episodes.
        robot_type: The robot's name, or None.
    """

    root: Path
    version: str
    fps: float
    features: Mapping[str, Mapping[str, Any]]
    data_path: str
    video_path: str | None
    chunks_size: int
    total_episodes: int
    total_frames: int
    robot_type: str | None

    @property
    def path(self) -> Path:
        """``meta/info.json``."""
        return self.root / INFO_PATH

    def video_keys(self) -> list[str]:
        """The features stored as videos, in info.json's order."""
        return [key for key, ft in self.features.items() if ft.get("dtype") == "video"]

    def names(self, key: str) -> list[str]:
        """The element names of feature ``key``, flattened (v2.x may nest them as ``{"motors": [...]}``).

        Raises:
            DatasetError: If the feature is absent or has no names.
        """
        feature = self.feature(key)
        names = feature.get("names")
        if isinstance(names, Mapping):
            names = [n for group in names.values() for n in (group if isinstance(group, list) else [group])]
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise DatasetError(f"{self.path}: feature {key!r} has no list of element names (names: {names!r})")
        return list(names)

    def feature(self, key: str) -> Mapping[str, Any]:
        """The entry of feature ``key``.

        Raises:
            DatasetError: If info.json has no such feature, naming the ones it has.
        """
        if key not in self.features:
            raise DatasetError(f"{self.path}: has no feature {key!r}; its features are {list(self.features)}")
        return self.features[key]


def read_info(root: str | Path) -> LeRobotInfo:
    """Read and check ``meta/info.json`` of a LeRobotDataset of codebase version v3.0 or v2.1.

    Raises:
        DatasetError: For a missing or unreadable file, a missing key, or another codebase version.
    """
    root = Path(root)
    path = root / INFO_PATH
    if not path.is_file():
        raise DatasetError(f"{path} is missing: {str(root)!r} is not a LeRobotDataset (it needs meta/info.json)")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path}: not valid JSON ({err})") from err
    missing = [key for key in _REQUIRED_INFO if key not in info]
    if missing:
        raise DatasetError(f"{path}: lacks the key(s) {missing} every LeRobotDataset's info.json has")
    version = info["codebase_version"]
    if version not in CODEBASE_VERSIONS:
        raise DatasetError(
            f"{path}: codebase_version {version!r} is not read here; the versions read are {list(CODEBASE_VERSIONS)} "
            "(LeRobot's own converter brings older datasets to v3.0)"
        )
    features = info["features"]
    if not isinstance(features, Mapping) or not all(isinstance(v, Mapping) for v in features.values()):
        raise DatasetError(f"{path}: 'features' must map each feature key to its entry")
    return LeRobotInfo(
        root=root,
        version=version,
        fps=float(info["fps"]),
        features=features,
        data_path=str(info["data_path"]),
        video_path=info.get("video_path"),
        chunks_size=int(info.get("chunks_size", 1000)),
        total_episodes=int(info["total_episodes"]),
        total_frames=int(info["total_frames"]),
        robot_type=info.get("robot_type"),
    )


@dataclass(frozen=True)
class EpisodeRef:
    """Where one episode lives.

    Attributes:
        index: ``episode_index``.
        length: Frames of the episode.
        data_file: The parquet file that holds its rows (with other episodes' in v3.0).
        videos: Video key -> (its mp4, the file's frame at which the episode starts).
    """

    index: int
    length: int
    data_file: Path
    videos: Mapping[str, tuple[Path, int]]


def read_episodes(info: LeRobotInfo) -> list[EpisodeRef]:
    """Every episode's files, from the episodes table (v3.0) or ``meta/episodes.jsonl`` (v2.1), by index.

    Raises:
        DatasetError: For a missing or damaged table, a missing column, or episodes that do not number
            0 .. total_episodes - 1.
    """
    refs = _episodes_v30(info) if info.version == "v3.0" else _episodes_v21(info)
    refs.sort(key=lambda r: r.index)
    if [r.index for r in refs] != list(range(info.total_episodes)):
        raise DatasetError(
            f"{info.path}: total_episodes is {info.total_episodes}, but the episodes listed are "
            f"{[r.index for r in refs][:20]}; they must be 0 .. {info.total_episodes - 1}"
        )
    return refs


def _episodes_v30(info: LeRobotInfo) -> list[EpisodeRef]:
    folder = info.root / "meta" / "episodes"
    files = sorted(folder.glob("chunk-*/file-*.parquet"))
    if not files:
        raise DatasetError(f"{folder}: holds no chunk-XXX/file-YYY.parquet; a v3.0 dataset lists its episodes there")
    keys = info.video_keys()
    columns = ["episode_index", "length", "data/chunk_index", "data/file_index"]
    for key in keys:
        columns += [f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"]
    refs = []
    for file in files:
        for row in read_parquet(file, columns).to_pylist():
            data = info.root / info.data_path.format(
                chunk_index=row["data/chunk_index"], file_index=row["data/file_index"]
            )
            videos = {}
            for key in keys:
                video = _video_path(
                    info, key, chunk_index=row[f"videos/{key}/chunk_index"], file_index=row[f"videos/{key}/file_index"]
                )
                videos[key] = (video, round(row[f"videos/{key}/from_timestamp"] * info.fps))
            refs.append(EpisodeRef(int(row["episode_index"]), int(row["length"]), data, videos))
    return refs


def _episodes_v21(info: LeRobotInfo) -> list[EpisodeRef]:
    path = info.root / "meta" / "episodes.jsonl"
    if not path.is_file():
        raise DatasetError(f"{path} is missing; a v2.1 dataset lists its episodes there")
    refs = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            index, length = int(row["episode_index"]), int(row["length"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
            raise DatasetError(
                f"{path}: line {number} is not an episode with episode_index and length ({err})"
            ) from err
        chunk = index // info.chunks_size
        data = info.root / info.data_path.format(episode_chunk=chunk, episode_index=index)
        videos = {
            key: (_video_path(info, key, episode_chunk=chunk, episode_index=index), 0) for key in info.video_keys()
        }
        refs.append(EpisodeRef(index, length, data, videos))
    return refs


def _video_path(info: LeRobotInfo, key: str, **where: int) -> Path:
    if info.video_path is None:
        raise DatasetError(f"{info.path}: feature {key!r} is a video, but video_path is null")
    try:
        return info.root / info.video_path.format(video_key=key, **where)
    except KeyError as err:
        raise DatasetError(
            f"{info.path}: video_path {info.video_path!r} names {err}, which {info.version} has not"
        ) from err
