"""The frame cache: decode every video once, resize, and keep the frames as memory-mapped uint8 arrays.

Decoding H.264 is the slowest step of reading the dataset, and a training run reads each frame many times, so
every (video file, list of frame indices) is decoded once, resized to the configured image size with
``cv2.INTER_AREA`` and stored as a ``(K, C, H, W)`` uint8 ``.npy`` file, one row per robot sample. Training
opens those files with ``np.load(mmap_mode="r")``: the pages live in the OS page cache, shared between
DataLoader workers, so resident memory does not grow with the size of the dataset.

:class:`FrameCache` is an :class:`~dlfd_lightning.data.store.ArrayStore`: it supplies the key parts (the
source file's identity, the frame indices, every preprocessing setting), the entry's shape and the decoding;
the store names, writes atomically, builds in parallel and opens.

Example::

    spec = FrameSpec(image_size=(122, 155))
    cache = FrameCache("cache/frames", spec, workers=2)
    jobs = [VideoJob(Path("Data/1/p1_left.mp4"), (0, 1, 1, 2))]
    cache.build(jobs)  # decodes what is missing, two videos at a time
    frames = cache.open(jobs[0])  # (4, 3, 122, 155) uint8, read-only memory map
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np
import numpy.typing as npt

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.store import ArrayStore, source_identity

__all__ = [
    "CACHE_FORMAT_VERSION",
    "DECODERS",
    "FrameCache",
    "FrameSpec",
    "VideoJob",
    "decode_frames",
    "decode_frames_pyav",
    "preprocess_frame",
]

CACHE_FORMAT_VERSION: Final = 2
"""Bump when the decoding or the stored layout changes, so old entries are no longer matched."""

_INTERPOLATION: Final = cv2.INTER_AREA  # the right filter for downscaling: averages, does not alias
_INTERPOLATION_NAME: Final = "INTER_AREA"  # spelled out in the key: OpenCV's enum values are not a contract
_UNSAFE_NAME: Final = re.compile(r"[^A-Za-z0-9_.]+")
DECODERS: Final = ("opencv", "pyav")


@dataclass(frozen=True)
class FrameSpec:
    """How frames are preprocessed before they are cached: every field is part of the cache key.

    Args:
        image_size: Output size ``(height, width)`` in pixels; frames are resized with ``cv2.INTER_AREA``
            without keeping the aspect ratio.
        grayscale: Store one grey channel instead of RGB.
    """

    image_size: tuple[int, int]
    grayscale: bool = False

    def __post_init__(self) -> None:
        size = self.image_size
        if (
            not isinstance(size, (tuple, list))
            or len(size) != 2
            or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v > 0 for v in size)
        ):
            raise DatasetError(f"FrameSpec.image_size must be (height, width) with two positive integers, got {size!r}")
        # a list from a YAML config becomes a tuple, so specs compare and hash by value
        object.__setattr__(self, "image_size", (int(size[0]), int(size[1])))

    @property
    def channels(self) -> int:
        """Channels per stored frame: 1 for grey, 3 for RGB."""
        return 1 if self.grayscale else 3

    def key_parts(self) -> dict[str, object]:
        """The preprocessing settings as cache-key parts (see :func:`cache_key`)."""
        return {
            "image_size": list(self.image_size),
            "color": "GRAY" if self.grayscale else "RGB",
            "interpolation": _INTERPOLATION_NAME,
        }


def _check_indices(path: Path, frame_indices: Iterable[int] | npt.NDArray[np.integer[Any]]) -> tuple[int, ...]:
    """Validate frame indices and return them as a tuple of Python ints (JSON- and hash-friendly)."""
    values = np.asarray(frame_indices if isinstance(frame_indices, np.ndarray) else list(frame_indices))
    if values.ndim != 1 or values.size == 0:
        raise DatasetError(
            f"{path}: frame_indices must be a non-empty 1-D list of video frame indices, got shape {values.shape}"
        )
    if not np.issubdtype(values.dtype, np.integer):
        raise DatasetError(f"{path}: frame_indices must be integers, got dtype {values.dtype}")
    if values.min() < 0:
        position = int(np.argmin(values))
        raise DatasetError(
            f"{path}: frame_indices[{position}] = {int(values[position])} is negative; frame indices start at 0"
        )
    return tuple(int(v) for v in values.tolist())


@dataclass(frozen=True)
class VideoJob:
    """One cache entry to build: a video file and the frame index of each stored row.

    Args:
        path: The video file.
        frame_indices: For each row to store, the index of the video frame (0 = first). Usually one per robot
            sample: non-decreasing, with repeats where two samples fall on one frame; any order is accepted.
            Numpy integer arrays are accepted and stored as a tuple of ints.
        decoder: ``opencv`` reads the file from its start (d-lfd's one trial per file); ``pyav`` seeks by
            timestamp to the first wanted frame (a LeRobotDataset's file of many episodes).

    Raises:
        DatasetError: If ``frame_indices`` is empty, not integer, or holds a negative index, or the decoder is
            unknown.
    """

    path: Path
    frame_indices: tuple[int, ...]
    decoder: str = "opencv"

    def __post_init__(self) -> None:
        path = Path(self.path)
        object.__setattr__(self, "path", path)
        object.__setattr__(self, "frame_indices", _check_indices(path, self.frame_indices))
        if self.decoder not in DECODERS:
            raise DatasetError(f"{path}: decoder {self.decoder!r} is not one of {list(DECODERS)}")


def preprocess_frame(bgr: cv2.typing.MatLike, spec: FrameSpec, out: npt.NDArray[np.uint8]) -> None:
    """Resize one decoded BGR frame and convert its colours, writing straight into ``out`` (C, H, W).

    Frames are stored channel-first, the layout models take, so serving a window is a plain copy with no
    transpose (a transpose per window cost more than everything else a batch does).
    """
    height, width = spec.image_size
    if spec.grayscale:
        # grey first: resizing one channel is a third of the work of resizing three
        grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)  # (H0, W0)
        cv2.resize(grey, (width, height), dst=out.reshape(height, width), interpolation=_INTERPOLATION)
    else:
        small = cv2.resize(bgr, (width, height), interpolation=_INTERPOLATION)  # (H, W, 3) BGR
        out[:] = small[:, :, ::-1].transpose(2, 0, 1)  # (3, H, W) RGB


def _store_frame(bgr: cv2.typing.MatLike, spec: FrameSpec, out: npt.NDArray[np.uint8], wanted: list[int]) -> None:
    """Preprocess one decoded frame into the rows ``wanted`` of ``out`` (K, C, H, W): resized once, then copied."""
    first = out[wanted[0]]  # (C, H, W), a contiguous view written in place
    preprocess_frame(bgr, spec, first)
    if len(wanted) > 1:  # two samples on one frame: copy, do not resize again
        out[wanted[1:]] = first


def _decode_target(
    path: str | Path,
    frame_indices: Iterable[int] | npt.NDArray[np.integer[Any]],
    spec: FrameSpec,
    out: npt.NDArray[np.uint8] | None,
    caller: str,
) -> tuple[Path, tuple[int, ...], npt.NDArray[np.uint8], dict[int, list[int]]]:
    """What both decoders start from: the checked path and indices, the output array, and each frame's rows.

    A video frame maps to the output rows that show it: a frame wanted twice is decoded and resized once.
    """
    path = Path(path)
    indices = _check_indices(path, frame_indices)
    if not path.is_file():
        raise DatasetError(f"video file not found: {path}")
    height, width = spec.image_size
    shape = (len(indices), spec.channels, height, width)
    if out is None:
        out = np.empty(shape, dtype=np.uint8)  # (K, C, H, W)
    elif out.shape != shape or out.dtype != np.uint8:
        raise ValueError(f"{caller}: out is {out.dtype} {out.shape}, the frames are uint8 {shape}")
    rows: dict[int, list[int]] = {}  # video frame index -> output rows that show it
    for row, index in enumerate(indices):
        rows.setdefault(index, []).append(row)
    return path, indices, out, rows


def decode_frames(
    path: str | Path,
    frame_indices: Iterable[int] | npt.NDArray[np.integer[Any]],
    spec: FrameSpec,
    *,
    decoder_threads: int = 1,
    out: npt.NDArray[np.uint8] | None = None,
) -> npt.NDArray[np.uint8]:
    """Decode the requested frames of one video, resized and colour-converted as ``spec`` says.

    The video is read sequentially up to the last requested frame (``grab`` for frames not needed, which
    skips the colour conversion; ``retrieve`` for the wanted ones) instead of seeking, because seeking in
    H.264 lands on key frames and is unreliable. A frame requested several times is decoded and resized once.

    Args:
        path: The video file.
        frame_indices: The video frame index of each output row (any order, repeats allowed).
        spec: Output size and colour.
        decoder_threads: Threads of the FFmpeg decoder; 0 takes OpenCV's default (one per core, up to 16).
            One is the default because these frames are small: on 2 cores, OpenCV's default spent 25 % more
            CPU and wall time for no gain, and parallelism comes from decoding one video per process instead
            (several DataLoader workers, each with a thread per core, would oversubscribe the machine).
        out: Where to write the frames (a cache entry's memory map, say); a new array when None.

    Returns:
        ``(K, C, H, W)`` uint8 frames, RGB or grey, ``K = len(frame_indices)``.

    Raises:
        DatasetError: If the indices are bad, the file is missing, OpenCV cannot open it, or it has fewer
            decodable frames than the largest index needs.
        ValueError: If ``out`` has another shape or dtype than the frames.
    """
    path, indices, out, rows = _decode_target(path, frame_indices, spec, out, "decode_frames")
    last = max(indices)

    params = [cv2.CAP_PROP_N_THREADS, decoder_threads] if decoder_threads > 0 else []
    capture = cv2.VideoCapture(str(path), cv2.CAP_ANY, params)
    try:
        if not capture.isOpened():
            raise DatasetError(
                f"OpenCV cannot open video {path}: not a video file, damaged, or in a codec this OpenCV "
                "build cannot decode"
            )
        for index in range(last + 1):
            if not capture.grab():
                raise DatasetError(
                    f"video {path} is truncated or too short: decoded {index} frames, but frame index {last} "
                    f"needs {last + 1}"
                )
            wanted = rows.get(index)
            if wanted is None:
                continue
            ok, bgr = capture.retrieve()  # (H0, W0, 3) BGR
            if not ok:
                raise DatasetError(f"video {path}: frame {index} was read but OpenCV could not decode it")
            _store_frame(bgr, spec, out, wanted)
    finally:
        capture.release()
    return out


def decode_frames_pyav(
    path: str | Path,
    frame_indices: Iterable[int] | npt.NDArray[np.integer[Any]],
    spec: FrameSpec,
    *,
    out: npt.NDArray[np.uint8] | None = None,
) -> npt.NDArray[np.uint8]:
    """:func:`decode_frames` through PyAV, seeking by timestamp to the first wanted frame.

    A frame's index is its presentation time times the stream's frame rate (from the stream's start), the way
    LeRobot locates an episode's frames by ``from_timestamp``; the seek lands on the key frame before the first
    wanted frame and decoding runs forward from there, so only one episode of a many-episode file is decoded.

    Raises:
        DatasetError: If the file is missing or not a video PyAV can open, or it ends before the last index.
    """
    import av

    path, indices, out, rows = _decode_target(path, frame_indices, spec, out, "decode_frames_pyav")
    first, last = min(indices), max(indices)
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError) as err:
        raise DatasetError(f"PyAV cannot open video {path}: not a video file or damaged ({err})") from err
    with container:
        if not container.streams.video:
            raise DatasetError(f"{path} holds no video stream")
        stream = container.streams.video[0]
        rate, base = float(stream.average_rate or 0), stream.time_base
        if rate <= 0 or base is None:
            raise DatasetError(f"{path}: its video stream has no frame rate or time base")
        start = stream.start_time or 0
        if first > 0:  # the key frame at or before the first wanted frame
            container.seek(start + int(first / rate / base), stream=stream, backward=True)
        seen = -1
        try:
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                seen = round(float((frame.pts - start) * base) * rate)
                wanted = rows.get(seen)
                if wanted is not None:
                    _store_frame(frame.to_ndarray(format="bgr24"), spec, out, wanted)
                if seen >= last:
                    break
        except av.FFmpegError as err:
            raise DatasetError(f"video {path} is damaged near frame {seen + 1}: {err}") from err
    if seen < last:
        raise DatasetError(
            f"video {path} is truncated or too short: it ends at frame {seen}, but frame {last} is needed"
        )
    return out


@contextmanager
def opencv_threads(count: int) -> Iterator[None]:
    """Set OpenCV's own thread pool to ``count`` threads inside the block, and back afterwards.

    A parallel build already runs one video per thread; OpenCV's pool on top would oversubscribe the cores.
    """
    before = cv2.getNumThreads()
    cv2.setNumThreads(count)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


class FrameCache(ArrayStore[VideoJob]):
    """Decoded, resized frames per (video, frame indices), as read-only memory-mapped uint8 arrays.

    Entries live in ``root`` as ``<trial>_<view>-<key>.npy`` (plus a ``.json`` sidecar with the key's inputs),
    where the key hashes the source file's identity, the frame indices, the preprocessing settings and
    :data:`CACHE_FORMAT_VERSION`.

    Args:
        root: The cache folder; created on the first build.
        spec: The preprocessing settings.
        workers: Videos decoded at once in :meth:`build` (one thread each); 0 decodes in the calling thread.
        progress: Show a tqdm progress bar while building.

    Raises:
        DatasetError: If ``workers`` is negative.
    """

    dtype = np.dtype(np.uint8)
    what = "frame cache"

    def __init__(self, root: str | Path, spec: FrameSpec, workers: int = 0, progress: bool = True) -> None:
        super().__init__(root, workers=workers, progress=progress)
        self.spec = spec

    def __repr__(self) -> str:
        return f"FrameCache(root={str(self.root)!r}, spec={self.spec!r}, workers={self.workers})"

    def key_parts(self, job: VideoJob) -> dict[str, object]:
        """Everything that decides the content of ``job``'s entry, as hashed into its key.

        Raises:
            DatasetError: If the video file does not exist.
        """
        # the decoder enters the key only when it is not OpenCV, so the entries of earlier releases still match
        decoder = {} if job.decoder == "opencv" else {"decoder": job.decoder}
        return {
            "kind": "frames",
            "format_version": CACHE_FORMAT_VERSION,
            "source": source_identity(job.path),
            "frame_indices": list(job.frame_indices),
            **decoder,
            **self.spec.key_parts(),
        }

    def label(self, job: VideoJob) -> str:
        """``<trial folder>_<video name>``, so a human can tell entries apart; the key keeps them unique.

        A LeRobot video (``videos/<key>/chunk-000/file-000.mp4``, many episodes) adds its key and first frame.
        """
        name = f"{job.path.parent.name}_{job.path.stem}"
        if job.decoder == "pyav":
            name = f"{job.path.parent.parent.name}_{name}_from{min(job.frame_indices)}"
        return _UNSAFE_NAME.sub("_", name).strip("_") or "video"

    def shape(self, job: VideoJob) -> tuple[int, ...]:
        """``(K, C, H, W)``: one frame per requested index."""
        return (len(job.frame_indices), self.spec.channels, *self.spec.image_size)

    def fill(self, job: VideoJob, out: np.ndarray) -> None:
        """Decode ``job``'s frames straight into ``out``."""
        if job.decoder == "pyav":
            decode_frames_pyav(job.path, job.frame_indices, self.spec, out=out)
        else:
            decode_frames(job.path, job.frame_indices, self.spec, out=out)

    def sidecar(self, job: VideoJob) -> dict[str, object]:
        """The version of the library that decoded the entry (OpenCV, or PyAV for a ``pyav`` job)."""
        if job.decoder == "pyav":
            import av

            return {"pyav": av.__version__}
        return {"opencv": cv2.__version__}

    def build(self, jobs: Sequence[VideoJob]) -> None:
        """Decode the missing entries of ``jobs`` (see :meth:`ArrayStore.build`), one OpenCV thread per video."""
        with opencv_threads(1):
            super().build(jobs)
