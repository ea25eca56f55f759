"""The keyed-array store: arrays computed once, kept as read-only memory maps, named by a hash of their inputs.

Both caches of the package are stores: the frame cache (decoded, resized video frames) and the feature cache
(a frozen encoder's latent vector of every frame). A store subclass says only what makes one entry (its key
parts, its shape and dtype, a human-readable label) and how to compute it (:meth:`ArrayStore.fill`, which
writes into the entry's memory map); this module does the rest, once:

- names: ``<label>-<key>.npy``, the key the first :data:`KEY_LENGTH` hex digits of the sha256 of the key
  parts as canonical JSON (:func:`cache_key`), so changed inputs make a new entry instead of reusing a
  stale one, and equal inputs never compute twice;
- atomic writes: an entry is computed straight into a memory-mapped ``.npy`` under a temporary name and
  renamed into place (:func:`~dlfd_lightning.core.files.atomic_path`), so a killed build leaves no half entry;
  a ``.json`` sidecar beside it records the key parts for humans;
- one builder at a time: :meth:`ArrayStore.build` holds a lock file in the store's folder, so processes
  that start together (the ranks of a distributed run, two runs) compute every entry once;
- reading: :meth:`ArrayStore.open` memoises one read-only memory map per entry and process and checks its
  shape and dtype;
- building: :meth:`ArrayStore.build` computes the missing entries in ``workers`` threads with a progress
  bar. Threads, not processes: the work is OpenCV decoding or torch kernels, which release the GIL, and
  every thread writes its entry straight to its own memory map, so nothing is pickled, no process is
  spawned (a spawned worker imports the parent's main module: torch and Lightning, seconds per worker),
  and no frame travels between processes.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any, Final, Generic, TypeVar

import numpy as np
from filelock import FileLock, Timeout
from tqdm.auto import tqdm

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.files import atomic_path, atomic_write_text, clean_stale_temps

__all__ = ["BUILD_LOCK", "KEY_LENGTH", "ArrayStore", "cache_key", "open_npy", "source_identity"]

log = logging.getLogger(__name__)

BUILD_LOCK: Final = ".build.lock"
"""The lock file in a store's folder held while one process builds entries (released by the OS at its exit)."""

KEY_LENGTH: Final = 16
"""Hex digits of the sha256 kept in an entry's name: 64 bits, no collision in any realistic cache."""

Job = TypeVar("Job")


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


def open_npy(path: str | Path) -> np.memmap[Any, Any]:
    """Open a cache entry read-only as a memory map, without loading it.

    Args:
        path: A ``.npy`` file written by :meth:`ArrayStore.build`.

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


class ArrayStore(ABC, Generic[Job]):
    """A folder of keyed ``.npy`` entries, one per job, built on demand and opened as read-only memory maps.

    Subclasses implement :meth:`key_parts`, :meth:`label`, :meth:`shape`, :meth:`fill` and set
    :attr:`dtype`; jobs must be hashable (frozen dataclasses). The store holds only paths and settings, so it
    pickles into DataLoader worker processes; each process opens its memory maps lazily and keeps them.

    Args:
        root: The folder; created on the first build.
        workers: Threads that compute entries in parallel in :meth:`build`; 0 computes in the calling thread.
        progress: Show a tqdm progress bar (in entries) while building.

    Raises:
        DatasetError: If ``workers`` is negative.
    """

    dtype: np.dtype[Any]
    """The dtype of every entry."""
    what: str = "cache entry"
    """How error messages and the progress bar name an entry."""

    def __init__(self, root: str | Path, workers: int = 0, progress: bool = True) -> None:
        if workers < 0:
            raise DatasetError(f"{type(self).__name__} workers must be >= 0 (0 = in the calling thread), got {workers}")
        self.root = Path(root)
        self.workers = workers
        self.progress = progress
        self._opened: dict[Any, np.memmap[Any, Any]] = {}  # per process, never pickled

    def __getstate__(self) -> dict[str, object]:
        state = self.__dict__.copy()
        state["_opened"] = {}  # memory maps belong to one process; the receiver opens its own
        return state

    # What a subclass supplies --------------------------------------------------------------------------
    @abstractmethod
    def key_parts(self, job: Job) -> dict[str, object]:
        """Everything that decides the content of ``job``'s entry (hashed into its key)."""

    @abstractmethod
    def label(self, job: Job) -> str:
        """The human-readable start of the entry's file name (e.g. ``<trial>_<view>``)."""

    @abstractmethod
    def shape(self, job: Job) -> tuple[int, ...]:
        """The shape of ``job``'s entry."""

    @abstractmethod
    def fill(self, job: Job, out: np.ndarray) -> None:
        """Compute ``job``'s entry into ``out`` (its writable memory map, of :meth:`shape` and :attr:`dtype`)."""

    def sidecar(self, job: Job) -> dict[str, object]:
        """Further facts for the entry's ``.json`` sidecar (the key parts are always there); none by default."""
        return {}

    # The store ---------------------------------------------------------------------------------------
    def path_for(self, job: Job) -> Path:
        """The entry file of ``job``, whether it exists yet or not."""
        return self.root / f"{self.label(job)}-{cache_key(self.key_parts(job))}.npy"

    def build(self, jobs: Sequence[Job]) -> None:
        """Compute and write the entries of ``jobs`` that are missing; present ones are not touched.

        One process builds a store at a time (a lock file, :data:`BUILD_LOCK`, in its folder): several ranks
        of a distributed run, or two runs started together, never compute an entry twice; the one that waited
        finds the entries written and builds only what is still missing. The lock dies with its process, so
        a killed build never blocks the next. Temporary files abandoned by killed builds are removed first.

        Args:
            jobs: The entries wanted. Duplicates are built once.

        Raises:
            DatasetError: For the first job that fails (a missing or damaged source, say). Entries finished
                before the error stay valid; queued ones are dropped.
        """
        if not self._missing(jobs):
            return
        self.root.mkdir(parents=True, exist_ok=True)
        lock = FileLock(self.root / BUILD_LOCK)
        try:
            lock.acquire(timeout=0)
        except Timeout:
            log.warning("%s: another process is building %s; waiting for it", self.what, self.root)
            lock.acquire()
        try:
            # what is missing now: the process that held the lock may have written some or all of it
            self._build_locked(self._missing(jobs))
        finally:
            lock.release()

    def _missing(self, jobs: Sequence[Job]) -> dict[Path, Job]:
        """The entries of ``jobs`` not on disk, each once, by target file."""
        missing: dict[Path, Job] = {}
        for job in jobs:
            target = self.path_for(job)
            if target not in missing and not target.exists():
                missing[target] = job
        return missing

    def _build_locked(self, missing: dict[Path, Job]) -> None:
        """Write ``missing`` (the caller holds the build lock)."""
        if not missing:
            return
        clean_stale_temps(self.root)
        with tqdm(total=len(missing), desc=self.what, unit="entry", disable=not self.progress) as bar:
            if self.workers == 0 or len(missing) == 1:
                for target, job in missing.items():
                    self._write(target, job)
                    bar.update()
                return
            with ThreadPoolExecutor(max_workers=min(self.workers, len(missing))) as pool:
                pending = {pool.submit(self._write, target, job) for target, job in missing.items()}
                try:
                    while pending:
                        done, pending = wait(pending, return_when=FIRST_EXCEPTION)
                        for future in done:
                            future.result()  # re-raises a thread's DatasetError here
                            bar.update()
                finally:
                    for future in pending:  # after an error, drop the queued jobs instead of computing them
                        future.cancel()

    def _write(self, target: Path, job: Job) -> None:
        """Compute one entry into a temporary memory map, rename it into place, then write its sidecar."""
        shape = self.shape(job)
        try:
            with atomic_path(target) as tmp:
                out = np.lib.format.open_memmap(tmp, mode="w+", dtype=self.dtype, shape=shape)
                try:
                    self.fill(job, out)
                    out.flush()
                finally:
                    del out  # closes the map before the rename
        except OSError as err:
            if err.errno not in (errno.ENOSPC, errno.EDQUOT):
                raise
            raise DatasetError(
                f"{self.what} {target}: no space left on the device of {self.root} ({err.strerror}); free space "
                "or point cache_dir at a larger disk and run again. Entries finished before it are kept; this "
                "one was not written"
            ) from err
        # The .npy is the commit point; the sidecar is for humans, so it comes second: a failed compute or
        # write leaves no file at all.
        sidecar = {"parts": self.key_parts(job), "shape": list(shape), "dtype": str(self.dtype), **self.sidecar(job)}
        atomic_write_text(target.with_suffix(".json"), json.dumps(_jsonable(sidecar), indent=1) + "\n")

    def open(self, job: Job) -> np.memmap[Any, Any]:
        """``job``'s entry as a read-only memory map, built first if missing.

        The map is kept open for the life of this process, so repeated calls cost a dict look-up.

        Raises:
            DatasetError: If the entry cannot be built, or an existing entry is damaged or has an unexpected
                shape or dtype.
        """
        array = self._opened.get(job)
        if array is not None:
            return array
        target = self.path_for(job)
        if not target.exists():
            self.build([job])
        array = open_npy(target)
        expected = self.shape(job)
        if array.shape != expected or array.dtype != self.dtype:
            raise DatasetError(
                f"{self.what} {target} holds {array.dtype} {array.shape}, expected {self.dtype} {expected}; "
                "delete it and the next build writes it again"
            )
        self._opened[job] = array
        return array
