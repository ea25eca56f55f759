"""The frame cache: decode every video once, resize, and keep the frames as memory-mapped uint8 arrays.

Decoding H.264 is the slowest step of reading the dataset, and a training run reads each frame many times, so
every (video file, list of frame indices) is decoded once, resized to the configured image size with
``cv2.INTER_AREA`` and stored as a ``(K, C, H, W)`` uint8 ``.npy`` file, one row per robot sample. Training
opens those files with ``np.load(mmap_mode="r")``: the pages live in the OS page cache, shared between
DataLoader workers, so resident memory does not grow with the size of the dataset.

An entry is named by a hash of everything that decides its content (the source file's identity, the frame
indices and every preprocessing setting), so a changed video or setting makes a new entry instead of silently
reusing a stale one, and identical inputs never decode twice. Entries are written under a temporary name and
renamed into place, so a build killed half-way never leaves a half-written entry behind.

The keying and atomic-write helpers (:func:`cache_key`, :func:`source_identity`, :func:`atomic_path`,
:func:`atomic_save_npy`, :func:`atomic_write_text`, :func:`clean_stale_temps`, :func:`open_npy`) carry no
frame-specific logic, so the feature cache (per-frame latent vectors of a frozen encoder) keys and writes
its entries with the same ones.

Example::

    spec = FrameSpec(image_size=(122, 155))
    cache = FrameCache("cache/frames", spec, workers=4)
    jobs = [VideoJob(Path("Data/1/p1_left.mp4"), (0, 1, 1, 2))]
    cache.build(jobs)  # decodes what is missing, in worker processes
    frames = cache.open(jobs[0])  # (4, 122, 155, 3) uint8, read-only memory map
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import re
import secrets
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import cv2
import numpy as np
import numpy.typing as npt
from tqdm.auto import tqdm

from dlfd_lightning.data.errors import DatasetError

__all__ = [
    "CACHE_FORMAT_VERSION",
    "KEY_LENGTH",
    "STALE_TEMP_AGE_S",
    "TEMP_MARKER",
    "FrameCache",
    "FrameSpec",
    "VideoJob",
    "atomic_path",
    "atomic_save_npy",
    "atomic_write_text",
    "cache_key",
    "clean_stale_temps",
    "decode_frames",
    "open_npy",
    "source_identity",
]

CACHE_FORMAT_VERSION: Final = 2
"""Bump when the decoding or the stored layout changes, so old entries are no longer matched."""

KEY_LENGTH: Final = 16
"""Hex digits of the sha256 kept in an entry's name: 64 bits, no collision in any realistic cache."""

TEMP_MARKER: Final = ".tmp-"
"""What marks a file as a write in progress: ``<name>.tmp-<pid>-<random>``. No reader ever opens one."""

STALE_TEMP_AGE_S: Final = 3600.0
"""A temporary file untouched this long belongs to a killed build. Younger ones may be another process's
write in progress (DDP ranks building the same cache, say), so they are left alone."""

_INTERPOLATION: Final = cv2.INTER_AREA  # the right filter for downscaling: averages, does not alias
_INTERPOLATION_NAME: Final = "INTER_AREA"  # spelled out in the key: OpenCV's enum values are not a contract


# Keying and atomic writes, shared with the feature cache ---------------------------------------------------


def _jsonable(value: object) -> Any:
    """Turn a key part into plain JSON data with one spelling per value (tuples and arrays become lists)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"cache key part {value!r} of type {type(value).__name__} has no stable JSON spelling")


def cache_key(parts: Mapping[str, object]) -> str:
    """Hash everything that decides a cache entry's content into a short, file-name-safe key.

    The parts are written as canonical JSON (sorted keys, no whitespace; tuples, lists and numpy arrays all as
    lists) and hashed with sha256, so equal inputs give equal keys across processes, runs and machines.

    Args:
        parts: The inputs of the entry, e.g. ``{"kind": "frames", "source": source_identity(path), ...}``.
            Values may be nested mappings, sequences, numpy arrays or scalars, paths, str, int, float, bool
            or None.

    Returns:
        The first :data:`KEY_LENGTH` hex digits of the sha256 of the canonical JSON.

    Raises:
        TypeError: If a part has no stable JSON spelling (an arbitrary object, say).
    """
    text = json.dumps(_jsonable(parts), sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:KEY_LENGTH]


def source_identity(path: str | Path) -> dict[str, object]:
    """Identify a source file cheaply, without reading it: resolved path, size in bytes and mtime in ns.

    Rewriting or touching the file changes the identity, so entries keyed on it are rebuilt; hashing the
    content instead would cost a full read of every video at every start.

    Args:
        path: The source file.

    Returns:
        ``{"path": <resolved path>, "size": <bytes>, "mtime_ns": <int>}``.

    Raises:
        DatasetError: If the file does not exist or is not a regular file.
    """
    resolved = Path(path).resolve()
    try:
        stat = resolved.stat()
    except FileNotFoundError:
        raise DatasetError(f"video file not found: {path} (resolved to {resolved})") from None
    if not resolved.is_file():
        raise DatasetError(f"video path {path} is not a regular file (resolved to {resolved})")
    return {"path": str(resolved), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns}


@contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Give a temporary path next to ``target`` and rename it onto ``target`` only if the block succeeds.

    The temporary file is ``<name>.tmp-<pid>-<random>`` in the same folder, so ``os.replace`` is an atomic
    rename on the same file system: readers see either no entry or the complete one. If the block raises, the
    temporary file is removed; if the process is killed, it stays behind under a name no reader opens, and
    :func:`clean_stale_temps` removes it later.

    Args:
        target: The final path. Its folder must exist.

    Yields:
        The temporary path to write. Write it with an open file object rather than a function that appends a
        suffix to the name (``np.save(path)`` appends ``.npy``).
    """
    target = Path(target)
    tmp = target.with_name(f"{target.name}{TEMP_MARKER}{os.getpid()}-{secrets.token_hex(4)}")
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        # BaseException too: a KeyboardInterrupt mid-write must not leave the temporary file behind either.
        tmp.unlink(missing_ok=True)
        raise


def atomic_save_npy(target: str | Path, array: npt.NDArray[Any]) -> None:
    """Write ``array`` as a ``.npy`` file at ``target`` atomically (see :func:`atomic_path`).

    Args:
        target: The final path, conventionally ending in ``.npy``. Its folder must exist.
        array: Any array of a plain dtype (object arrays are refused: they would need pickling to load).
    """
    with atomic_path(target) as tmp, tmp.open("xb") as file:
        np.save(file, array, allow_pickle=False)


def atomic_write_text(target: str | Path, text: str) -> None:
    """Write a UTF-8 text file at ``target`` atomically (see :func:`atomic_path`).

    Args:
        target: The final path. Its folder must exist.
        text: The content.
    """
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")


def clean_stale_temps(root: str | Path, max_age_s: float = STALE_TEMP_AGE_S) -> list[Path]:
    """Remove temporary files left in ``root`` by killed writes.

    Only files older than ``max_age_s`` go: a younger one may be a write in progress in another process.

    Args:
        root: The cache folder (not searched recursively).
        max_age_s: Age in seconds, by modification time, from which a temporary file counts as abandoned.

    Returns:
        The files removed.
    """
    root = Path(root)
    if not root.is_dir():
        return []
    removed = []
    now = time.time()
    for path in root.glob(f"*{TEMP_MARKER}*"):
        try:
            if now - path.stat().st_mtime >= max_age_s:
                path.unlink()
                removed.append(path)
        except FileNotFoundError:  # its writer renamed or removed it meanwhile
            continue
    return removed


def open_npy(path: str | Path) -> np.memmap[Any, Any]:
    """Open a cache entry read-only as a memory map, without loading it.

    Args:
        path: A ``.npy`` file written by :func:`atomic_save_npy`.

    Returns:
        The read-only memory-mapped array.

    Raises:
        DatasetError: If the file is not a readable ``.npy`` file (damaged by a crash of the machine, say).
    """
    try:
        array = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as err:
        raise DatasetError(
            f"cache entry {path} is damaged ({err}); delete it and the next build writes it again"
        ) from err
    if not isinstance(array, np.memmap):  # np.load gives a plain array for 0-byte payloads
        raise DatasetError(f"cache entry {path} holds no array data; delete it and build again")
    return array


# Frames ----------------------------------------------------------------------------------------------------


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

    Raises:
        DatasetError: If ``frame_indices`` is empty, not integer, or holds a negative index.
    """

    path: Path
    frame_indices: tuple[int, ...]

    def __post_init__(self) -> None:
        path = Path(self.path)
        object.__setattr__(self, "path", path)
        object.__setattr__(self, "frame_indices", _check_indices(path, self.frame_indices))


def _preprocess(bgr: cv2.typing.MatLike, spec: FrameSpec, out: npt.NDArray[np.uint8]) -> None:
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


def decode_frames(
    path: str | Path,
    frame_indices: Iterable[int] | npt.NDArray[np.integer[Any]],
    spec: FrameSpec,
    *,
    decoder_threads: int = 1,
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

    Returns:
        ``(K, C, H, W)`` uint8 frames, RGB or grey, ``K = len(frame_indices)``.

    Raises:
        DatasetError: If the indices are bad, the file is missing, OpenCV cannot open it, or it has fewer
            decodable frames than the largest index needs.
    """
    path = Path(path)
    indices = _check_indices(path, frame_indices)
    if not path.is_file():
        raise DatasetError(f"video file not found: {path}")
    height, width = spec.image_size
    out = np.empty((len(indices), spec.channels, height, width), dtype=np.uint8)  # (K, C, H, W)
    rows: dict[int, list[int]] = {}  # video frame index -> output rows that show it
    for row, index in enumerate(indices):
        rows.setdefault(index, []).append(row)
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
            first = out[wanted[0]]  # (C, H, W), a contiguous view written in place
            _preprocess(bgr, spec, first)
            if len(wanted) > 1:  # two samples on one frame: copy, do not resize again
                out[wanted[1:]] = first
    finally:
        capture.release()
    return out


def _init_worker() -> None:
    """Keep each worker process on one core: the pool already runs one video per core."""
    cv2.setNumThreads(1)


def _build_entry(target: Path, job: VideoJob, spec: FrameSpec, parts: Mapping[str, object]) -> None:
    """Decode one job and write its entry and sidecar; runs in a worker process or in-process."""
    frames = decode_frames(job.path, job.frame_indices, spec)  # (K, C, H, W)
    atomic_save_npy(target, frames)
    # The .npy is the commit point; the sidecar is for humans, so it comes second: a failed decode or write
    # leaves no file at all.
    sidecar = {
        "key": cache_key(parts),
        "parts": parts,
        "shape": list(frames.shape),
        "dtype": str(frames.dtype),
        "opencv": cv2.__version__,
    }
    atomic_write_text(target.with_suffix(".json"), json.dumps(_jsonable(sidecar), indent=1) + "\n")


_UNSAFE_NAME: Final = re.compile(r"[^A-Za-z0-9_.]+")


class FrameCache:
    """Decoded, resized frames per (video, frame indices), as read-only memory-mapped uint8 arrays.

    Entries live in ``root`` as ``<trial>_<view>-<key>.npy`` (plus a ``.json`` sidecar with the key's inputs),
    where the key hashes the source file's identity, the frame indices, the preprocessing settings and
    :data:`CACHE_FORMAT_VERSION`. The object holds only paths and settings, so it pickles into DataLoader
    worker processes; each process opens its memory maps lazily and keeps them open.

    Args:
        root: The cache folder; created on the first build.
        spec: The preprocessing settings.
        workers: Processes that decode in parallel in :meth:`build`; 0 decodes in this process.
        progress: Show a tqdm progress bar while building.

    Raises:
        DatasetError: If ``workers`` is negative.
    """

    def __init__(self, root: str | Path, spec: FrameSpec, workers: int = 0, progress: bool = True) -> None:
        if workers < 0:
            raise DatasetError(f"FrameCache workers must be >= 0 (0 = decode in-process), got {workers}")
        self.root = Path(root)
        self.spec = spec
        self.workers = workers
        self.progress = progress
        self._opened: dict[VideoJob, np.memmap[Any, Any]] = {}  # per process, never pickled

    def __getstate__(self) -> dict[str, object]:
        state = self.__dict__.copy()
        state["_opened"] = {}  # memory maps belong to one process; the receiver opens its own
        return state

    def __repr__(self) -> str:
        return f"FrameCache(root={str(self.root)!r}, spec={self.spec!r}, workers={self.workers})"

    def key_parts(self, job: VideoJob) -> dict[str, object]:
        """Everything that decides the content of ``job``'s entry, as hashed into its key.

        Raises:
            DatasetError: If the video file does not exist.
        """
        return {
            "kind": "frames",
            "format_version": CACHE_FORMAT_VERSION,
            "source": source_identity(job.path),
            "frame_indices": list(job.frame_indices),
            **self.spec.key_parts(),
        }

    def path_for(self, job: VideoJob) -> Path:
        """The entry file of ``job``, whether it exists yet or not.

        Raises:
            DatasetError: If the video file does not exist.
        """
        return self._target(job, self.key_parts(job))

    def _target(self, job: VideoJob, parts: Mapping[str, object]) -> Path:
        # trial folder and view in the name, so a human can tell entries apart; the key keeps them unique
        label = _UNSAFE_NAME.sub("_", f"{job.path.parent.name}_{job.path.stem}").strip("_") or "video"
        return self.root / f"{label}-{cache_key(parts)}.npy"

    def build(self, jobs: Sequence[VideoJob]) -> None:
        """Decode and write the entries of ``jobs`` that are missing; present ones are not touched.

        With ``workers > 0`` and more than one missing entry, the videos are decoded in that many worker
        processes (spawned, not forked: forking a process whose OpenCV or OpenMP thread pools have run can
        hang the child); each worker writes its entry itself, so no frames travel between processes. Every
        video is decoded on one thread (see :func:`decode_frames`). Temporary files abandoned by killed
        builds are removed first.

        Args:
            jobs: The entries wanted. Duplicates are built once.

        Raises:
            DatasetError: For the first job whose video is missing, unreadable or too short, or whose indices
                are bad. Entries finished before the error stay valid.
        """
        missing: dict[Path, tuple[VideoJob, dict[str, object]]] = {}
        for job in jobs:
            parts = self.key_parts(job)
            target = self._target(job, parts)
            if target not in missing and not target.exists():
                missing[target] = (job, parts)
        if not missing:
            return
        self.root.mkdir(parents=True, exist_ok=True)
        clean_stale_temps(self.root)

        with tqdm(total=len(missing), desc="frame cache", unit="video", disable=not self.progress) as bar:
            if self.workers == 0 or len(missing) == 1:
                # one video gains nothing from a pool, and open() of a single entry should not spawn one
                for target, (job, parts) in missing.items():
                    _build_entry(target, job, self.spec, parts)
                    bar.update()
                return
            pool = ProcessPoolExecutor(
                max_workers=min(self.workers, len(missing)),
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
            )
            try:
                pending = {
                    pool.submit(_build_entry, target, job, self.spec, parts) for target, (job, parts) in missing.items()
                }
                while pending:
                    done, pending = wait(pending, return_when=FIRST_EXCEPTION)
                    for future in done:
                        future.result()  # re-raises a worker's DatasetError here
                        bar.update()
            finally:
                # after an error, drop the queued jobs instead of decoding them for nothing
                pool.shutdown(wait=True, cancel_futures=True)

    def open(self, job: VideoJob) -> np.memmap[Any, Any]:
        """The frames of ``job`` as a read-only ``(K, C, H, W)`` uint8 memory map, built first if missing.

        The map is kept open for the life of this process, so repeated calls cost a dict look-up.

        Raises:
            DatasetError: If the entry cannot be built, or an existing entry is damaged or has an unexpected
                shape or dtype.
        """
        frames = self._opened.get(job)
        if frames is not None:
            return frames
        target = self.path_for(job)
        if not target.exists():
            self.build([job])
        frames = open_npy(target)
        height, width = self.spec.image_size
        expected = (len(job.frame_indices), self.spec.channels, height, width)
        if frames.shape != expected or frames.dtype != np.uint8:
            raise DatasetError(
                f"cache entry {target} holds {frames.dtype} {frames.shape}, expected uint8 {expected}; "
                "delete it and the next build writes it again"
            )
        self._opened[job] = frames
        return frames
