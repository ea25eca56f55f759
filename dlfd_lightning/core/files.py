"""Atomic file writes: a reader sees no file or the whole file, never half of one.

Every file the package writes for later reading (cache entries, their sidecars, prediction tables, converted
checkpoints) goes through :func:`atomic_path`: written under a temporary name in the target's folder, then
renamed onto the target. A killed write leaves only a temporary file that no reader opens, which
:func:`clean_stale_temps` removes once it is old enough.
"""

from __future__ import annotations

import os
import secrets
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Final

__all__ = [
    "STALE_TEMP_AGE_S",
    "TEMP_MARKER",
    "atomic_folder",
    "atomic_path",
    "atomic_write_text",
    "clean_stale_temps",
]

TEMP_MARKER: Final = ".tmp-"
"""What marks a file as a write in progress: ``<name>.tmp-<pid>-<random>``. No reader ever opens one."""

STALE_TEMP_AGE_S: Final = 3600.0
"""A temporary file untouched this long belongs to a killed write. Younger ones may be another process's
write in progress (DDP ranks building the same cache, say), so they are left alone."""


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


@contextmanager
def atomic_folder(target: str | Path) -> Iterator[Path]:
    """Give a temporary folder next to ``target`` and rename it to ``target`` only if the block succeeds.

    The folder's files appear together or not at all: a failed block removes the temporary folder, and
    ``target`` is never created half-filled.

    Args:
        target: The folder to create. It must not exist; its parent is created.

    Raises:
        FileExistsError: If ``target`` exists (nothing already written is replaced).
    """
    target = Path(target)
    if target.exists():
        raise FileExistsError(f"{target} exists; give a new folder (nothing there is replaced)")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f"{target.name}{TEMP_MARKER}{os.getpid()}-{secrets.token_hex(4)}")
    tmp.mkdir()
    try:
        yield tmp
        tmp.rename(target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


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
