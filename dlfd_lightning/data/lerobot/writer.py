"""Write a LeRobotDataset v3.0 with pyarrow and PyAV: the files LeRobot's own ``finalize()`` leaves.

:class:`LeRobotWriter` takes episodes one at a time (their per-frame feature columns and each camera's frames)
and writes, into a temporary sibling folder renamed into place by :meth:`LeRobotWriter.finalize` (an
interrupted export leaves no half-written dataset):

* ``data/chunk-000/file-000.parquet``: one row group per episode, the features as fixed-size lists (scalars
  for shape (1,)), with the Hugging Face ``datasets`` schema in the file's metadata as LeRobot writes it;
* ``videos/<key>/chunk-000/file-000.mp4``: each camera's episodes one after the other, h264 / yuv420p at
  constant rate factor 18, a key frame every 10 frames (LeRobot's default is 2, made for decoding single frames
  at random; on d-lfd's frames 10 gives a file a third the size that decodes 36% faster, and a frame at random
  costs at most 9 more decoded);
* ``meta/episodes/chunk-000/file-000.parquet``, ``meta/tasks.parquet``, ``meta/info.json``, ``meta/stats.json``.

The statistics are LeRobot's (min, max, mean, std, count, q01, q10, q50, q90, q99; images per channel in
[0, 1] over at most 100 frames of each episode), with exact quantiles where LeRobot's are from a histogram.
Everything is written into one chunk and file: the layout a reader must handle, and what LeRobot writes for
datasets under its 100 MB (data) and 200 MB (video) file sizes; larger exports stay readable as one file.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Final

import numpy as np

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.lerobot.layout import DEFAULT_FEATURES, EPISODES_PATH_V30, INFO_PATH
from dlfd_lightning.data.lerobot.stats import aggregate_stats, feature_stats, image_stats, plain_stats

__all__ = ["IMAGE_STATS_FRAMES", "LeRobotWriter"]

DATA_PATH: Final = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH: Final = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
IMAGE_STATS_FRAMES: Final = 100
"""Frames of an episode its image statistics are computed on, evenly spaced (LeRobot samples about as many)."""
GOP: Final = 10
CRF: Final = 18
_DEFAULT_SPECS: Final = {
    "timestamp": ("float32", [1]),
    "frame_index": ("int64", [1]),
    "episode_index": ("int64", [1]),
    "index": ("int64", [1]),
    "task_index": ("int64", [1]),
}


class _VideoFile:
    """One camera's mp4 of all episodes, encoded as frames arrive."""

    def __init__(self, path: Path, fps: int, height: int, width: int) -> None:
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), mode="w")
        self.stream = self.container.add_stream("libx264", rate=fps)
        self.stream.width, self.stream.height, self.stream.pix_fmt = width, height, "yuv420p"
        self.stream.options = {"crf": str(CRF), "g": str(GOP), "preset": "medium"}
        self.frames = 0

    def add(self, rgb: np.ndarray) -> None:
        import av

        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


class LeRobotWriter:
    """Write episodes as a LeRobotDataset v3.0 (see the module's docstring for the files).

    Args:
        out: The dataset folder to create; it must not exist.
        fps: Frames per second.
        features: Feature key -> ``{"dtype", "shape", "names"}`` of every per-frame feature (not the five
            every dataset has), video features with ``"dtype": "video"`` and shape (height, width, 3).
        task: The one task string of every episode.
        robot_type: The robot's name in info.json.

    Raises:
        DatasetError: If ``out`` exists, or a feature's description is incomplete.
    """

    def __init__(
        self, out: str | Path, fps: int, features: Mapping[str, Mapping[str, Any]], task: str, robot_type: str
    ) -> None:
        self.out = Path(out)
        if self.out.exists():
            raise DatasetError(f"{self.out} exists; give a new folder (an export never writes over a dataset)")
        for key, ft in features.items():
            if "dtype" not in ft or "shape" not in ft:
                raise DatasetError(f"feature {key!r} needs a dtype and a shape, got {dict(ft)}")
        self.fps, self.task, self.robot_type = fps, task, robot_type
        self.features = {k: dict(v) for k, v in features.items()}
        self.video_keys = [k for k, ft in self.features.items() if ft["dtype"] == "video"]
        self.row_keys = [k for k in self.features if k not in self.video_keys]
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.staging = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.", dir=self.out.parent))
        self.videos = {
            key: _VideoFile(
                self.staging / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0),
                fps,
                int(self.features[key]["shape"][0]),
                int(self.features[key]["shape"][1]),
            )
            for key in self.video_keys
        }
        self.batches: list[Any] = []
        self.episodes: list[dict[str, Any]] = []  # the episodes table's columns of each episode, stats aside
        self.stats: list[dict[str, dict[str, np.ndarray]]] = []  # feature -> its statistics, per episode
        self.frames_written = 0

    def _rows(
        self, index: int, columns: Mapping[str, np.ndarray], frames: Mapping[str, Iterable[np.ndarray]]
    ) -> dict[str, np.ndarray]:
        """Episode ``index``'s checked (N, size) columns, with LeRobot's timestamp and index columns added.

        Raises:
            DatasetError: For a missing feature or a column of another length or size.
        """
        lengths = {len(columns[k]) for k in self.row_keys if k in columns}
        missing = [k for k in self.row_keys if k not in columns] + [k for k in self.video_keys if k not in frames]
        if missing or len(lengths) != 1:
            raise DatasetError(f"episode {index}: missing features {missing} or columns of unequal lengths {lengths}")
        n = lengths.pop()
        rows: dict[str, np.ndarray] = {}
        for key in self.row_keys:
            ft = self.features[key]
            value = np.asarray(columns[key], dtype=ft["dtype"]).reshape(n, -1)  # (N, size)
            if value.shape[1] != int(np.prod(ft["shape"])):
                raise DatasetError(f"episode {index}: {key} has {value.shape[1]} values per frame, not {ft['shape']}")
            rows[key] = value
        frame_index = np.arange(n)
        rows["timestamp"] = (frame_index / self.fps).astype(np.float32)[:, None]
        rows["frame_index"] = frame_index[:, None]
        rows["episode_index"] = np.full((n, 1), index)
        rows["index"] = (self.frames_written + frame_index)[:, None]
        rows["task_index"] = np.zeros((n, 1), dtype=np.int64)
        return rows

    def _encode(self, index: int, key: str, frames: Iterable[np.ndarray], n: int) -> dict[str, np.ndarray]:
        """Encode episode ``index``'s ``n`` frames (H, W, 3) uint8 of video ``key``; their image statistics.

        Raises:
            DatasetError: For a frame of another size or dtype, or another count of frames than ``n``.
        """
        video = self.videos[key]
        start = video.frames
        # the image statistics come from IMAGE_STATS_FRAMES frames spread over the episode, not from all of them
        sampled = set(np.linspace(0, n - 1, min(n, IMAGE_STATS_FRAMES)).round().astype(int).tolist())
        kept = []
        for k, rgb in enumerate(frames):
            if rgb.shape != tuple(self.features[key]["shape"]) or rgb.dtype != np.uint8:
                raise DatasetError(
                    f"episode {index}: a frame of {key} is {rgb.dtype} {rgb.shape}, the feature says uint8 "
                    f"{tuple(self.features[key]['shape'])}"
                )
            video.add(rgb)
            if k in sampled:
                kept.append(rgb)
        if video.frames - start != n:
            raise DatasetError(f"episode {index}: {key} has {video.frames - start} frames for {n} rows")
        return image_stats(np.stack(kept))

    def add_episode(self, columns: Mapping[str, np.ndarray], frames: Mapping[str, Iterable[np.ndarray]]) -> None:
        """Append one episode: ``columns`` (N, size) per row feature, ``frames`` (H, W, 3) uint8 RGB per video.

        Raises:
            DatasetError: For a missing or misshapen column, or a camera with another frame count or size. Some
                of the episode's frames may be encoded by then: :meth:`abort` is the only way on.
        """
        index = len(self.episodes)
        rows = self._rows(index, columns, frames)
        n = len(rows["index"])
        episode: dict[str, Any] = {
            "episode_index": index,
            "tasks": [self.task],
            "length": n,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": self.frames_written,
            "dataset_to_index": self.frames_written + n,
        }
        stats: dict[str, dict[str, np.ndarray]] = {}
        for key in self.video_keys:
            start = self.videos[key].frames
            stats[key] = self._encode(index, key, frames[key], n)
            episode |= {
                f"videos/{key}/chunk_index": 0,
                f"videos/{key}/file_index": 0,
                f"videos/{key}/from_timestamp": start / self.fps,
                f"videos/{key}/to_timestamp": self.videos[key].frames / self.fps,
            }
        for key in [*self.row_keys, *DEFAULT_FEATURES]:
            stats[key] = feature_stats(rows[key])
        self.episodes.append(episode)
        self.stats.append(stats)
        self.batches.append(self._record_batch(rows))
        self.frames_written += n

    def finalize(self) -> Path:
        """Close the videos, write the tables, info.json and stats.json, and move the dataset into place.

        Raises:
            DatasetError: If no episode was added.
        """
        import pyarrow as pa
        import pyarrow.parquet as pq

        try:
            if not self.episodes:
                raise DatasetError(f"{self.out}: no episode to write")
            for video in self.videos.values():
                video.close()
            data = self.staging / DATA_PATH.format(chunk_index=0, file_index=0)
            data.parent.mkdir(parents=True)
            with pq.ParquetWriter(data, self.batches[0].schema) as writer:
                for batch in self.batches:  # one row group per episode, as LeRobot writes
                    writer.write_table(pa.Table.from_batches([batch]))
            self._write_episodes()
            self._write_tasks()
            order = [*self.features, *DEFAULT_FEATURES]
            total = {key: aggregate_stats([stats[key] for stats in self.stats]) for key in order}
            (self.staging / "meta" / "stats.json").write_text(
                json.dumps({k: plain_stats(v) for k, v in total.items()}, indent=4)
            )
            (self.staging / INFO_PATH).write_text(json.dumps(self._info(), indent=4))
            self.staging.rename(self.out)
        except BaseException:
            self.abort()
            raise
        return self.out

    def abort(self) -> None:
        """Drop what was written (the staging folder); the output folder is never created."""
        for video in self.videos.values():
            try:
                video.container.close()
            except Exception:  # a container that failed mid-write may not close cleanly; it is deleted anyway
                pass
        shutil.rmtree(self.staging, ignore_errors=True)

    # internals -------------------------------------------------------------------------------------------
    def _all_specs(self) -> dict[str, tuple[str, list[int]]]:
        specs = {k: (str(ft["dtype"]), list(ft["shape"])) for k, ft in self.features.items() if k in self.row_keys}
        return {**specs, **_DEFAULT_SPECS}

    def _record_batch(self, rows: Mapping[str, np.ndarray]) -> Any:
        import pyarrow as pa

        arrays, fields, hf = [], [], dict[str, Any]()
        for key, (dtype, shape) in self._all_specs().items():
            value = rows[key]
            flat = pa.array(value.reshape(-1))
            if shape == [1]:
                array = flat
                hf[key] = {"dtype": dtype, "_type": "Value"}
            else:
                array = pa.FixedSizeListArray.from_arrays(flat, value.shape[1])
                hf[key] = {"feature": {"dtype": dtype, "_type": "Value"}, "length": value.shape[1], "_type": "List"}
            arrays.append(array)
            fields.append(pa.field(key, array.type))
        # the Hugging Face datasets schema LeRobot's loader reads the features from
        metadata = {b"huggingface": json.dumps({"info": {"features": hf}}).encode()}
        return pa.RecordBatch.from_arrays(arrays, schema=pa.schema(fields, metadata=metadata))

    def _write_episodes(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        order = [*self.features, *DEFAULT_FEATURES]
        records = []
        for episode, stats in zip(self.episodes, self.stats, strict=True):
            record = dict(episode)
            for key in order:
                for stat, value in stats[key].items():
                    record[f"stats/{key}/{stat}"] = np.asarray(value).tolist()
            record["meta/episodes/chunk_index"] = 0
            record["meta/episodes/file_index"] = 0
            records.append(record)
        path = self.staging / EPISODES_PATH_V30.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(records), path)

    def _write_tasks(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        # pandas' index metadata, as LeRobot's DataFrame.to_parquet writes it: pandas reads the task as the index
        pandas_meta = {
            "index_columns": ["__index_level_0__"],
            "column_indexes": [
                {
                    "name": None,
                    "field_name": None,
                    "pandas_type": "unicode",
                    "numpy_type": "str",
                    "metadata": {"encoding": "UTF-8"},
                }
            ],
            "columns": [
                {
                    "name": "task_index",
                    "field_name": "task_index",
                    "pandas_type": "int64",
                    "numpy_type": "int64",
                    "metadata": None,
                },
                {
                    "name": None,
                    "field_name": "__index_level_0__",
                    "pandas_type": "object",
                    "numpy_type": "str",
                    "metadata": None,
                },
            ],
            "attributes": {},
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.0",
        }
        schema = pa.schema(
            [pa.field("task_index", pa.int64()), pa.field("__index_level_0__", pa.large_string())],
            metadata={b"pandas": json.dumps(pandas_meta).encode()},
        )
        table = pa.Table.from_arrays(
            [pa.array([0], pa.int64()), pa.array([self.task], pa.large_string())], schema=schema
        )
        pq.write_table(table, self.staging / "meta" / "tasks.parquet")

    def _info(self) -> dict[str, Any]:
        features: dict[str, Any] = {}
        for key, ft in self.features.items():
            entry = {"dtype": ft["dtype"], "shape": list(ft["shape"]), "names": ft.get("names")}
            if ft["dtype"] == "video":
                height, width, channels = ft["shape"]
                entry["names"] = ["height", "width", "channels"]
                entry["info"] = {
                    "video.height": height,
                    "video.width": width,
                    "video.codec": "h264",
                    "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": False,
                    "video.fps": self.fps,
                    "video.channels": channels,
                    "has_audio": False,
                }
            features[key] = entry
        for key, (dtype, shape) in _DEFAULT_SPECS.items():
            features[key] = {"dtype": dtype, "shape": shape, "names": None}
        return {
            "codebase_version": "v3.0",
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.frames_written,
            "total_tasks": 1,
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video_keys else None,
            "features": features,
        }
