"""The checks of :func:`~dlfd_lightning.data.synthetic.dataset.write_synthetic_dataset`'s arguments."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dlfd_lightning.core.constants import ALL_VIEWS
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.synthetic._rig import CameraOffset


def _is_whole(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _check_whole(name: str, value: object, minimum: int, hint: str) -> None:
    if not (isinstance(value, int | np.integer) and not isinstance(value, bool) and int(value) >= minimum):
        raise DatasetError(f"{name}={value!r}: need a whole number >= {minimum} {hint}".rstrip())


def check_offset(camera_offset: Sequence[float]) -> CameraOffset:
    """The camera offset as three floats, or a DatasetError naming what is wrong with it."""
    values = tuple(camera_offset)
    if len(values) != 3 or not all(isinstance(v, int | float) and np.isfinite(v) for v in values):
        raise DatasetError(
            f"camera_offset={list(values)!r}: need three finite numbers (azimuth deg, elevation deg, distance mm)"
        )
    if not -40.0 <= float(values[1]) <= 40.0 or float(values[2]) <= -80.0:
        # beyond these a pair looks from under the table or sits inside the scene
        raise DatasetError(
            f"camera_offset={list(values)!r}: elevation offset must lie in [-40, 40] deg and distance offset above "
            "-80 mm"
        )
    return float(values[0]), float(values[1]), float(values[2])


def check_arguments(
    out: Path, trials: int, seed: int, views: Sequence[str], samples: tuple[int, int], workers: int
) -> tuple[str, ...]:
    """Validate the arguments of write_synthetic_dataset; returns the views without duplicates."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"out={str(out)!r} already exists and is not an empty folder; pick a new path or remove it")
    _check_whole("trials", trials, 1, "(the real dataset has 60)")
    _check_whole("seed", seed, 0, "")
    _check_whole("workers", workers, 1, "")
    if len(samples) != 2 or not all(_is_whole(v) for v in samples) or not 2 <= samples[0] <= samples[1]:
        raise DatasetError(f"samples={samples!r}: need an inclusive range (lo, hi) with 2 <= lo <= hi, e.g. (129, 220)")
    unknown = [v for v in views if v not in ALL_VIEWS]
    if unknown:
        raise DatasetError(f"views: unknown view(s) {unknown}; choose from {list(ALL_VIEWS)}")
    return tuple(dict.fromkeys(views))
