"""LeRobot datasets the tests make: a v3.0 export rewritten in the v2.1 layout (as LeRobot 0.3 wrote it: one parquet
and one mp4 per episode, ``meta/episodes.jsonl``, ``meta/tasks.jsonl``), and another robot's dataset whose action is
a 3-D position."""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from dlfd_lightning.data.lerobot.reader import LeRobotFeatures
from dlfd_lightning.data.lerobot.writer import LeRobotWriter

V21_DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
V21_VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


def _frames(path: Path, first: int, count: int) -> list[np.ndarray]:
    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    return frames[first : first + count]


def _encode(path: Path, frames: list[np.ndarray], fps: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "18", "g": "2"}
        for rgb in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(rgb, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def to_v21(v30: Path, out: Path) -> Path:
    """Rewrite the v3.0 dataset ``v30`` as v2.1 at ``out``."""
    info = json.loads((v30 / "meta" / "info.json").read_text())
    fps = int(info["fps"])
    data = pq.read_table(v30 / "data" / "chunk-000" / "file-000.parquet")
    episodes = pq.read_table(v30 / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    video_keys = [k for k, ft in info["features"].items() if ft["dtype"] == "video"]
    lines = []
    for episode in episodes:
        index = episode["episode_index"]
        rows = data.filter(pc.equal(data["episode_index"], index))
        path = out / V21_DATA.format(episode_chunk=0, episode_index=index)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(rows, path)
        for key in video_keys:
            first = round(episode[f"videos/{key}/from_timestamp"] * fps)
            video = v30 / info["video_path"].format(video_key=key, chunk_index=0, file_index=0)
            _encode(
                out / V21_VIDEO.format(episode_chunk=0, video_key=key, episode_index=index),
                _frames(video, first, episode["length"]),
                fps,
            )
        lines.append(json.dumps({"episode_index": index, "tasks": episode["tasks"], "length": episode["length"]}))
    (out / "meta").mkdir(parents=True, exist_ok=True)
    (out / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    (out / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": episodes[0]["tasks"][0]}) + "\n")
    for key in ("data_files_size_in_mb", "video_files_size_in_mb"):
        info.pop(key, None)
    info |= {
        "codebase_version": "v2.1",
        "data_path": V21_DATA,
        "video_path": V21_VIDEO,
        "total_chunks": 1,
        "total_videos": len(episodes) * len(video_keys),
    }
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return out


POSITION_MAPPING = LeRobotFeatures(
    action_layout="position", measured=("ee.x", "ee.y", "ee.z"), joints=(), other_pose=(), other_joints=()
)
"""The mapping of :func:`position_dataset`."""


def position_dataset(out: Path, episodes: int = 2, length: int = 12) -> Path:
    """A dataset of another robot: a 5-D state (gripper x, y, z, opening, wrist), a 3-D position action (the
    next position: the state's plus 0.1), one 32x40 camera ``top`` of random frames."""
    names = ["ee.x", "ee.y", "ee.z", "gripper", "wrist"]
    features = {
        "observation.state": {"dtype": "float32", "shape": [5], "names": names},
        "action": {"dtype": "float32", "shape": [3], "names": ["ee.x.cmd", "ee.y.cmd", "ee.z.cmd"]},
        "observation.images.top": {"dtype": "video", "shape": [32, 40, 3], "names": None},
    }
    writer = LeRobotWriter(out, 25, features, "pick", "arm")
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        state = rng.normal(size=(length, 5)).cumsum(axis=0)
        frames = (rng.random((length, 32, 40, 3)) * 255).astype(np.uint8)
        writer.add_episode(
            {"observation.state": state, "action": state[:, :3] + 0.1}, {"observation.images.top": iter(frames)}
        )
    return writer.finalize()
