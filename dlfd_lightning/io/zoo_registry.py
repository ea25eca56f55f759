"""The zoo's entries: one :class:`Weights` record per trained model, read from the zoo folder's ``*/entry.json``.

Every entry's facts (its file's sha256, task, views, shapes, figures, online rule) are the ``entry.json`` beside
its weights (:mod:`~dlfd_lightning.io.zoo_entry` has the schema); :data:`REGISTRY` holds them by name, read
once when this module is imported. Neither this module nor those it imports need torch: ``zoo list``,
``zoo show`` and ``zoo verify`` run in an install without it.
"""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path
from typing import Final

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.io.format import ZOO_PREFIX
from dlfd_lightning.io.zoo_entry import ENTRY_FILE, WEIGHTS_FILE, Entry, Weights, read_entry_file

__all__ = [
    "REGISTRY",
    "WEIGHTS_FILE",
    "ZOO_DIR_VARIABLE",
    "ZOO_PACKAGE",
    "Weights",
    "get_weights",
    "list_pretrained",
    "read_entries",
    "zoo_dir",
]

ZOO_PACKAGE: Final = "dlfd_lightning.zoo_files"
"""The package the repository's ``zoo/`` folder is installed as."""


ZOO_DIR_VARIABLE: Final = "DLFD_ZOO_DIR"
"""The environment variable that points the zoo at another folder of the same layout."""


def zoo_dir() -> Path:
    """The zoo folder: ``$DLFD_ZOO_DIR`` if set, else the package's own (``zoo/`` of the repository).

    Raises:
        CheckpointError: If neither is there.
    """
    override = os.environ.get(ZOO_DIR_VARIABLE)
    if override:
        return Path(override)
    try:
        return Path(str(importlib.resources.files(ZOO_PACKAGE)))
    except ModuleNotFoundError:  # a checkout on PYTHONPATH, or an install made before the zoo existed
        checkout = Path(__file__).resolve().parents[2] / "zoo"
        if checkout.is_dir():
            return checkout
        raise CheckpointError(
            f"the zoo's files ({ZOO_PACKAGE}) are not installed: reinstall the package (pip install -e . in a "
            f"checkout) or set {ZOO_DIR_VARIABLE}"
        ) from None


def read_entries(folder: Path) -> dict[str, Entry]:
    """Every entry of a zoo folder by name: its ``*/entry.json``, each checked (:func:`read_entry_file`).

    Raises:
        CheckpointError: For a file that does not hold a valid entry, naming it and the field.
    """
    return {entry.weights.name: entry for entry in map(read_entry_file, sorted(folder.glob(f"*/{ENTRY_FILE}")))}


REGISTRY: Final[dict[str, Weights]] = {name: entry.weights for name, entry in read_entries(zoo_dir()).items()}
"""Every zoo entry by name, from the zoo folder's ``entry.json`` files (tests add their own entries here)."""


def list_pretrained() -> list[str]:
    """The names of the zoo's entries."""
    return sorted(REGISTRY)


def get_weights(name: str) -> Weights:
    """The registry entry ``name`` (a leading ``zoo:`` is accepted).

    Raises:
        CheckpointError: For a name the zoo does not have, listing those it has.
    """
    key = name.removeprefix(ZOO_PREFIX)
    if key not in REGISTRY:
        raise CheckpointError(f"the zoo has no entry {key!r}; it has {list_pretrained()}")
    return REGISTRY[key]
