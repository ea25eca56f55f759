"""An entry's weights file found (shipped, cached or downloaded) and checked against its sha256, without torch."""

from __future__ import annotations

import hashlib
import os
import shutil
import urllib.request
from pathlib import Path

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.files import atomic_path
from dlfd_lightning.io.zoo_registry import ZOO_DIR_VARIABLE, Weights, get_weights, zoo_dir

__all__ = ["file_sha256", "verify"]


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _cache_dir() -> Path:
    root = os.environ.get("DLFD_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "dlfd_lightning") / "zoo"


def _local_file(weights: Weights) -> Path:
    """The entry's file in the zoo folder, else in the download cache (fetched there first if it has a url)."""
    shipped = zoo_dir() / weights.file
    if shipped.is_file():
        return shipped
    cached = _cache_dir() / weights.file
    if cached.is_file():
        return cached
    if weights.url is None:
        raise CheckpointError(
            f"zoo entry {weights.name!r}: {shipped} is missing and the entry has no url to download it from; "
            f"reinstall the package or set {ZOO_DIR_VARIABLE} to a folder that holds it"
        )
    cached.parent.mkdir(parents=True, exist_ok=True)
    # checked before it gets the entry's name: a broken or foreign download leaves nothing behind
    with atomic_path(cached) as tmp:
        with urllib.request.urlopen(weights.url, timeout=60) as response, tmp.open("wb") as file:
            shutil.copyfileobj(response, file)
        _check_sha256(weights, tmp, f"the download of {weights.url}")
    return cached


def _check_sha256(weights: Weights, path: Path, what: str) -> None:
    actual = file_sha256(path)
    if actual != weights.sha256:
        raise CheckpointError(
            f"zoo entry {weights.name!r}: {what} has sha256 {actual}, the registry expects {weights.sha256}; the "
            "file is damaged or was replaced: reinstall the package (or delete it from the download cache)"
        )


def verify(name: str) -> Path:
    """The entry's weights file, after checking its sha256 against the registry.

    Raises:
        CheckpointError: If the file is missing, or its bytes are not those the registry names.
    """
    weights = get_weights(name)
    path = _local_file(weights)
    _check_sha256(weights, path, str(path))
    return path
