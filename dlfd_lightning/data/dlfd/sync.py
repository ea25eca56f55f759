"""The d-lfd sync rule: where each trial's video offset comes from and which video frame each robot sample shows."""

from __future__ import annotations

import csv
from collections.abc import Mapping
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from dlfd_lightning.core.errors import DatasetError

FPS_TOLERANCE = 0.01  # frame rates of the views of one trial may differ by this much
SYNC_COVERAGE = 0.9  # logging may outrun the video by a few frames (real trials: up to 3%), not by 10%

SyncSource = str | Path | Mapping[int, float]
"""Where the per-trial offsets come from: a name, a CSV path or trial -> seconds (see :func:`resolve_sync`)."""


def packaged_sync_offsets() -> dict[int, float]:
    """The published per-trial sync offsets of the d-lfd release.

    Logging starts when the red cross appears in the video; these are the seconds at which it does, for
    trials 1-60 of Ghalamzan et al., "Deep-LfD: Deep robot learning from demonstrations", Software Impacts
    2021 (doi 10.1016/j.simpa.2021.100087), dataset arXiv 2012.02458 (MIT licence).
    """
    text = resources.files("dlfd_lightning.data.dlfd").joinpath("resources/dlfd_sync_start_s.csv").read_text()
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


def common_frame_count(videos: Mapping[str, Path]) -> tuple[int, float]:
    """Frame count and rate that every view's video shares; unequal counts or rates raise a DatasetError."""
    infos = {v: video_info(p) for v, p in videos.items()}
    counts = {v: info[0] for v, info in infos.items()}
    if len(set(counts.values())) > 1:
        folder = next(iter(videos.values())).parent
        raise DatasetError(f"{folder}: the views have unequal frame counts {counts}; every view must match")
    rates = [info[1] for info in infos.values()]
    if max(rates) - min(rates) > FPS_TOLERANCE:
        raise DatasetError(f"{next(iter(videos.values())).parent}: the views have unequal frame rates {rates}")
    return next(iter(counts.values())), rates[0]
