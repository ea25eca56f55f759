"""A LeRobotDataset (v3.0 or v2.1) as the package's trials: a :class:`~dlfd_lightning.data.dlfd.reader.Trial` each.

:class:`LeRobotFeatures` says which features are the camera views, the state and the action, and which state
elements are the measured counterpart of the action (what persistence and constant velocity extrapolate), the
tissue arm's joints and the other arm's pose and joints. Its defaults are the names the package's exporter
writes (:mod:`~dlfd_lightning.apps.lerobot.export`), which are also those of the LeRobot-written fixture: a
d-lfd export reads back with no mapping at all.

Trial numbers are ``observation.meta.trial`` where the dataset has it (the exporter writes the d-lfd trial
number there), else ``episode_index + 1``, so that trial numbers start at 1 as in d-lfd.

Frames are read from the episode's video from the file's frame ``from_timestamp * fps`` on, decoded with PyAV
by timestamp (:func:`~dlfd_lightning.data.frames.decode_frames`): a v3.0 file holds many episodes, and reading
each from the file's start would decode every earlier episode again.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.dlfd.layout import _ranges
from dlfd_lightning.data.dlfd.reader import Trial
from dlfd_lightning.data.frames import VideoJob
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
    EpisodeRef,
    LeRobotInfo,
    arm_names,
    read_episodes,
    read_info,
    read_parquet,
)
from dlfd_lightning.data.poses import align_quaternions, continuous_quaternions

__all__ = ["ACTION_LAYOUTS", "LeRobotFeatures", "LeRobotSource"]

log = logging.getLogger(__name__)

ACTION_LAYOUTS: Final = {"pose": 7, "position": 3}
"""The action layouts read, and their sizes: ``pose`` (qx, qy, qz, qw, x, y, z), ``position`` (x, y, z)."""
_IDENTITY_QUATERNION: Final = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class LeRobotFeatures:
    """Which features of a LeRobotDataset the model reads and predicts (``source.format: lerobot``).

    Attributes:
        images: Prefix of the camera features: view ``v`` is the video feature ``<images><v>``.
        state: The state feature (a vector with named elements).
        action: The action feature: the command to predict.
        action_layout: ``pose`` (7: unit quaternion x, y, z, w then position) or ``position`` (3: x, y, z;
            the orientation is then held at the identity and its errors are 0 by construction).
        measured: Names of the state elements that measure what the action commands, in the action's order
            (7 for ``pose``, 3 for ``position``): the current pose persistence repeats and constant velocity
            extrapolates.
        joints: Names of 6 state elements that are the commanded arm's joints; empty: the dataset has none
            (zeros are served).
        other_pose: Names of 7 state elements holding the other arm's pose (Arm 1's); empty: none (zeros).
        other_joints: Names of 6 state elements holding the other arm's joints; empty: none (zeros).
    """

    images: str = IMAGES_PREFIX
    state: str = STATE_KEY
    action: str = ACTION_KEY
    action_layout: str = "pose"
    measured: tuple[str, ...] = arm_names(2, POSE_ELEMENTS)
    joints: tuple[str, ...] = arm_names(2, JOINT_ELEMENTS)
    other_pose: tuple[str, ...] = arm_names(1, POSE_ELEMENTS)
    other_joints: tuple[str, ...] = arm_names(1, JOINT_ELEMENTS)

    def __post_init__(self) -> None:
        """Check the layout and the counts of the named elements."""
        for name in ("measured", "joints", "other_pose", "other_joints"):
            object.__setattr__(self, name, tuple(str(v) for v in getattr(self, name)))
        if self.action_layout not in ACTION_LAYOUTS:
            raise DatasetError(
                f"lerobot.action_layout {self.action_layout!r} is not one of {list(ACTION_LAYOUTS)}; joint-space "
                "actions are not read yet (the package's targets, metrics and baselines are poses)"
            )
        sizes = {
            "measured": (ACTION_LAYOUTS[self.action_layout],),
            "joints": (0, 6),
            "other_pose": (0, 7),
            "other_joints": (0, 6),
        }
        for name, allowed in sizes.items():
            count = len(getattr(self, name))
            if count not in allowed:
                raise DatasetError(
                    f"lerobot.{name} names {count} state elements; it takes "
                    f"{' or '.join(str(a) for a in allowed)} (layout {self.action_layout!r})"
                )


class LeRobotSource:
    """The episodes of a LeRobotDataset folder as trials, their calibration and their frames' video jobs.

    Args:
        root: The dataset folder (the one holding ``meta/info.json``).
        features: The mapping of features onto the package's inputs and target.

    Raises:
        DatasetError: For a folder that is not a v3.0 or v2.1 LeRobotDataset, or a mapped feature or element
            it lacks, naming the file and key.
    """

    def __init__(self, root: str | Path, features: LeRobotFeatures | None = None) -> None:
        self.root = Path(root)
        self.features = features or LeRobotFeatures()
        if not self.root.is_dir():
            raise DatasetError(f"dataset root {str(self.root)!r} does not exist")
        self.info: LeRobotInfo = read_info(self.root)
        self._calibration_noted = False
        self.episodes: list[EpisodeRef] = read_episodes(self.info)
        f = self.features
        state_names = self.info.names(f.state)
        self._state_index = {
            name: self._indices(state_names, getattr(f, name), f"lerobot.{name}", f.state)
            for name in ("measured", "joints", "other_pose", "other_joints")
        }
        action_size = int(np.prod(self.info.feature(f.action).get("shape", [0])))
        if action_size != ACTION_LAYOUTS[f.action_layout]:
            raise DatasetError(
                f"{self.info.path}: feature {f.action!r} has {action_size} elements, but lerobot.action_layout "
                f"{f.action_layout!r} takes {ACTION_LAYOUTS[f.action_layout]}"
            )
        self._tables: dict[Path, Any] = {}
        self._numbers: list[int] | None = None

    def __repr__(self) -> str:
        return f"LeRobotSource(root={str(self.root)!r}, version={self.info.version!r})"

    # what the data module asks -------------------------------------------------------------------------
    def views(self) -> list[str]:
        """The camera views: the video features under ``features.images``, without the prefix."""
        prefix = self.features.images
        return [key[len(prefix) :] for key in self.info.video_keys() if key.startswith(prefix)]

    def trials(self) -> list[int]:
        """Trial numbers of the episodes, sorted (``observation.meta.trial``, else ``episode_index + 1``)."""
        return sorted(self._episode_numbers())

    def check_trials(self, trials: Sequence[int]) -> None:
        """Raise a :class:`DatasetError` naming every requested trial the dataset lacks."""
        have = self.trials()
        missing = sorted(set(trials) - set(have))
        if missing:
            raise DatasetError(
                f"trials {missing} are not in {str(self.root)!r} (it holds {_ranges(have)}: episode_index + 1, or "
                f"{TRIAL_KEY}); choose trials that exist"
            )

    def read(self, number: int, views: Sequence[str] = ()) -> Trial:
        """Trial ``number``: its kinematics in physical units and, for ``views``, its videos and frame indices.

        Raises:
            DatasetError: For an unknown trial or view, a missing video file, or rows that do not match the
                episodes table.
        """
        self.check_trials([number])
        ref = self._episode(number)
        f, info = self.features, self.info
        optional = [key for key in (ARM1_COMMAND_KEY, CROSS_KEY, TARGET_KEY) if key in info.features]
        rows = self._rows(ref, [f.state, f.action, "frame_index", *optional])
        n = len(rows["frame_index"])
        where = f"episode {ref.index} of {ref.data_file}"
        if n != ref.length:
            raise DatasetError(f"{where}: has {n} rows, but the episodes table gives it length {ref.length}")
        frame_index = rows["frame_index"].astype(np.int64)[:, 0]  # (N,)
        if not np.array_equal(frame_index, np.arange(n)):
            raise DatasetError(f"{where}: frame_index is not 0 .. {n - 1} in order")
        state, action = rows[f.state], rows[f.action]  # (N, D), (N, A) float64
        measured, target = state[:, self._state_index["measured"]], action
        if f.action_layout == "position":  # (N, 3) -> (N, 7) with the orientation held at the identity
            measured, target = (
                np.concatenate([np.tile(_IDENTITY_QUATERNION, (n, 1)), p], axis=1) for p in (measured, target)
            )
        arm2_pose = continuous_quaternions(measured)
        other = self._state_index["other_pose"]
        arm1_pose = (
            continuous_quaternions(state[:, other]) if other else np.tile((0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0), (n, 1))
        )
        arm1_next = align_quaternions(rows[ARM1_COMMAND_KEY], arm1_pose) if ARM1_COMMAND_KEY in rows else arm1_pose
        cross = rows[CROSS_KEY].reshape(n, 6, 2) if CROSS_KEY in rows else np.zeros((n, 6, 2))
        videos = self._videos(ref, views)
        return Trial(
            number=number,
            arm1_joints=self._select(state, "other_joints", n),
            arm2_joints=self._select(state, "joints", n),
            arm1_pose=arm1_pose,
            arm2_pose=arm2_pose,
            arm1_next=arm1_next,
            arm2_next=align_quaternions(target, arm2_pose),
            cross_px=cross,
            target_cam3=rows[TARGET_KEY] if TARGET_KEY in rows else np.zeros((n, 3)),
            frame_index=frame_index,
            videos={view: path for view, (path, _) in videos.items()},
            num_frames=n,
            start_s=0.0,
        )

    def jobs(self, trial: Trial, views: Sequence[str]) -> list[VideoJob]:
        """The frame cache's job of each view: the episode's frames within its video file, decoded by PyAV."""
        videos = self._videos(self._episode(trial.number), views)
        return [VideoJob(videos[v][0], tuple(int(i) for i in videos[v][1] + trial.frame_index), "pyav") for v in views]

    def calibration(self, views: Sequence[str]) -> np.ndarray:
        """(V, 24) calibration of ``views`` from ``observation.meta.calibration`` (zeros where it is absent)."""
        if CALIBRATION_KEY not in self.info.features:
            if not self._calibration_noted:  # once per dataset, not at every stage's setup
                log.warning("%s has no %s: the views' calibration input is zero", self.root, CALIBRATION_KEY)
                self._calibration_noted = True
            return np.zeros((len(views), len(CALIBRATION_ELEMENTS)))
        names = self.info.names(CALIBRATION_KEY)
        wanted = [f"{view}.{element}" for view in views for element in CALIBRATION_ELEMENTS]
        index = self._indices(names, wanted, "the calibration of the views", CALIBRATION_KEY)
        first = self._rows(self.episodes[0], [CALIBRATION_KEY])[CALIBRATION_KEY][0]  # constant over frames
        return first[index].reshape(len(views), len(CALIBRATION_ELEMENTS))

    # internals -----------------------------------------------------------------------------------------
    def _episode_numbers(self) -> list[int]:
        """The trial number of each episode, in episode order (read once)."""
        if self._numbers is None:
            if TRIAL_KEY in self.info.features:
                numbers = [int(self._rows(ref, [TRIAL_KEY])[TRIAL_KEY][0, 0]) for ref in self.episodes]
            else:
                numbers = [ref.index + 1 for ref in self.episodes]
            if len(set(numbers)) != len(numbers):
                raise DatasetError(f"{self.root}: {TRIAL_KEY} repeats a trial number across episodes: {numbers}")
            self._numbers = numbers
        return self._numbers

    def _episode(self, number: int) -> EpisodeRef:
        return self.episodes[self._episode_numbers().index(number)]

    def _videos(self, ref: EpisodeRef, views: Sequence[str]) -> dict[str, tuple[Path, int]]:
        have = self.views()
        unknown = [v for v in views if v not in have]
        if unknown:
            raise DatasetError(
                f"views {unknown} are not video features of {self.info.path} (its views are {have}, the features "
                f"{self.features.images}<view>)"
            )
        out = {}
        for view in views:
            path, first = ref.videos[self.features.images + view]
            if not path.is_file():
                raise DatasetError(f"video file not found: {path} (view {view!r} of episode {ref.index})")
            out[view] = (path, first)
        return out

    def _indices(self, names: Sequence[str], wanted: Sequence[str], setting: str, key: str) -> list[int]:
        missing = [w for w in wanted if w not in names]
        if missing:
            raise DatasetError(
                f"{self.info.path}: {setting} names {missing}, which feature {key!r} does not have (its elements: "
                f"{list(names)[:30]})"
            )
        return [list(names).index(w) for w in wanted]

    def _select(self, state: np.ndarray, name: str, n: int) -> np.ndarray:
        index = self._state_index[name]
        return state[:, index] if index else np.zeros((n, 6))

    def _rows(self, ref: EpisodeRef, keys: Sequence[str]) -> dict[str, np.ndarray]:
        """``keys`` of the episode's rows, each (N, size) float64 (frame_index and the trial int64)."""
        import pyarrow.compute as pc

        for key in keys:
            self.info.feature(key)
        path = ref.data_file
        if path not in self._tables:
            self._tables[path] = read_parquet(path)
        table = self._tables[path]
        missing = [k for k in [*keys, "episode_index"] if k not in table.column_names]
        if missing:
            raise DatasetError(f"{path}: has no column(s) {missing}, which {self.info.path} lists as features")
        rows = table.filter(pc.equal(table["episode_index"], ref.index))
        return {key: _matrix(rows[key], len(rows), path, key) for key in keys}


def _matrix(column: Any, n: int, path: Path, key: str) -> np.ndarray:
    """A column of scalars or of fixed-size lists as an (N, size) array: float64, or int64 for integers."""
    import pyarrow as pa
    import pyarrow.compute as pc

    column = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    values = (
        pc.list_flatten(column) if pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) else column
    )
    array = np.asarray(values.to_numpy(zero_copy_only=False))
    if n and array.size % n:
        raise DatasetError(f"{path}: column {key!r} does not hold the same number of values in every row")
    dtype = np.int64 if np.issubdtype(array.dtype, np.integer) else np.float64
    return array.astype(dtype).reshape(n, -1 if n else 0)
