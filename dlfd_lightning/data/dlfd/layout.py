"""The d-lfd folder layout and its checks: ``Data/``, its trials and videos, the sample counts, the calibration."""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dlfd_lightning.core.constants import ALL_VIEWS, CAMERA_PAIRS
from dlfd_lightning.core.errors import DatasetError


def data_dir(root: str | Path) -> Path:
    """Return ``root/Data`` after checking that it exists."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(
            f"dataset root {str(root)!r} does not exist; give the folder that holds Data/ "
            "(e.g. --data.source.root ../shared/d-lfd) or write synthetic data with `python -m dlfd_lightning synth`"
        )
    data = root / "Data"
    if not data.is_dir():
        raise DatasetError(f"dataset root {str(root)!r} has no Data/ folder; it is not in the d-lfd layout")
    return data


def available_trials(root: str | Path) -> list[int]:
    """Trial numbers whose ``Data/<n>/Data.mat`` exists under ``root``, sorted."""
    data = data_dir(root)
    return sorted(int(p.name) for p in data.iterdir() if p.name.isdigit() and (p / "Data.mat").is_file())


def check_trials(root: str | Path, trials: Sequence[int]) -> None:
    """Raise a :class:`DatasetError` listing every requested trial that ``root`` lacks."""
    have = set(available_trials(root))
    missing = sorted(set(trials) - have)
    if missing:
        raise DatasetError(
            f"trials {missing} are not in {str(root)!r} (it holds {_ranges(sorted(have))}); "
            "choose trials that exist, e.g. a split of the ones listed"
        )


def check_views(root: str | Path, trial: int, views: Sequence[str]) -> None:
    """Raise a :class:`DatasetError` naming the requested views whose video is missing for ``trial``."""
    unknown = [v for v in views if v not in ALL_VIEWS]
    if unknown:
        raise DatasetError(f"unknown camera views {unknown}; views are named {list(ALL_VIEWS)}")
    folder = data_dir(root) / str(trial)
    missing = [v for v in views if not (folder / f"{v}.mp4").is_file()]
    if missing:
        have = [v for v in ALL_VIEWS if (folder / f"{v}.mp4").is_file()]
        raise DatasetError(
            f"views {missing} have no video in {str(folder)!r} (it holds {have}); ask only for views it has"
        )


def read_dataset_sizes(root: str | Path) -> list[int] | None:
    """Sample counts of ``Data/DatasetSize.csv`` (one per trial, trial 1 first), or None when it is absent."""
    path = data_dir(root) / "DatasetSize.csv"
    if not path.is_file():
        return None
    try:
        values = [float(x) for x in path.read_text().replace("\n", ",").split(",") if x.strip()]
    except ValueError as err:
        raise DatasetError(f"{path}: expected one line of comma-separated sample counts ({err})") from err
    if any(v != int(v) or v <= 0 for v in values):
        raise DatasetError(f"{path}: sample counts must be positive integers, got {values}")
    return [int(v) for v in values]


def read_calibration(root: str | Path, views: Sequence[str]) -> np.ndarray:
    """Camera calibration of each view from ``Data/calibrationData.csv``.

    Rows 1, 3, 5 (R1_P1..P3) and 7, 9, 11 (R2_P1..P3) relate arm bases to the left camera of a pair as
    [rotation row-major (9), translation mm (3)]; the row after each, a 3x4 [R|t] row-major, is taken as
    the right camera. A view's vector is its row for Arm 1 then its row for Arm 2, both as [R (9), t (3)].

    Returns:
        (V, 24) float64, in the order of ``views``.
    """
    path = data_dir(root) / "calibrationData.csv"
    if not path.is_file():
        raise DatasetError(f"{path} is missing; the camera calibration of the views is read from it")
    try:
        rows = np.loadtxt(path, delimiter=",", ndmin=2)
    except ValueError as err:
        raise DatasetError(f"{path}: expected 12 rows of 12 comma-separated numbers ({err})") from err
    if rows.shape != (12, 12):
        raise DatasetError(f"{path}: expected 12 rows x 12 values, found {rows.shape[0]} x {rows.shape[1]}")
    if not np.isfinite(rows).all():
        raise DatasetError(f"{path}: holds NaN or inf")
    # odd rows are [R row-major (9), t (3)], even rows a 3x4 [R|t] row-major: bring both to (R, t)
    rot = np.where(
        np.arange(12)[:, None, None] % 2 == 0, rows[:, :9].reshape(12, 3, 3), rows.reshape(12, 3, 4)[:, :, :3]
    )  # (12, 3, 3)
    trans = np.where(np.arange(12)[:, None] % 2 == 0, rows[:, 9:], rows.reshape(12, 3, 4)[:, :, 3])  # (12, 3)
    deviation = np.abs(rot @ rot.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    if (deviation > 1e-2).any():  # the CSV keeps 4-5 digits, so orthonormality holds only to about 1e-3
        row = int(np.argmax(deviation))
        layout = "[R row-major, t]" if row % 2 == 0 else "3x4 [R|t] row-major"
        raise DatasetError(f"{path}: row {row + 1} ({layout}) does not hold an orthonormal rotation")
    rows = np.concatenate([rot.reshape(12, 9), trans], axis=1)  # (12, 12) all as [R, t]
    out = []
    for view in views:
        if view not in ALL_VIEWS:
            raise DatasetError(f"unknown camera view {view!r}; views are named {list(ALL_VIEWS)}")
        pair, side = view.split("_")
        row = 2 * CAMERA_PAIRS.index(pair) + (side == "right")
        out.append(np.concatenate([rows[row], rows[row + 6]]))
    return np.stack(out)


def _ranges(values: list[int]) -> str:
    """Format sorted [1, 2, 3, 7] as 'trials 1-3, 7'."""
    if not values:
        return "no trials"
    # consecutive numbers share value - position, so each run is one group
    runs = [[v for _, v in group] for _, group in itertools.groupby(enumerate(values), lambda p: p[1] - p[0])]
    return "trials " + ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else f"{r[0]}" for r in runs)
