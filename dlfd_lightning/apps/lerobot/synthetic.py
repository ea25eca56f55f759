"""Synthetic trials written as the ``synth`` command asks: in the d-lfd layout, or as a LeRobotDataset v3.0."""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Final, cast

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.synthetic.dataset import write_synthetic_dataset

FORMATS: Final = ("dlfd", "lerobot")
"""``dlfd``: the d-lfd layout; ``lerobot``: a LeRobotDataset v3.0 of the same trials, every view."""


def write_synthetic(
    out: str | Path,
    layout: str = "dlfd",
    trials: int = 60,
    seed: int = 0,
    workers: int = 2,
    camera_offset: Sequence[float] = (0.0, 0.0, 0.0),
) -> Path:
    """Write ``trials`` synthetic trials at ``out`` in ``layout`` (:data:`FORMATS`), with a progress bar.

    The LeRobot dataset is exported from the d-lfd layout, written to a staging folder beside ``out`` and dropped
    afterwards; its folder is printed (``wrote OUT``).

    Returns:
        ``out``.

    Raises:
        DatasetError: For an ``out`` that holds files (a LeRobot export's that exists at all), or bad arguments.
    """
    out = Path(out)
    if layout == "lerobot" and out.exists():
        raise DatasetError(f"{out} exists; give a new folder (an export never writes over a dataset)")
    offset = cast("tuple[float, float, float]", tuple(camera_offset))  # checked by write_synthetic_dataset

    def write(root: Path) -> Path:
        return write_synthetic_dataset(root, trials, seed, workers=workers, progress=True, camera_offset=offset)

    if layout == "dlfd":
        return write(out)
    from dlfd_lightning.apps.lerobot.export import export_dlfd

    # the generator writes the d-lfd layout; the export reads it like the real release's, then it is dropped
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{out.name}-dlfd.", dir=out.parent) as staging:
        write(Path(staging) / "dlfd")
        written = export_dlfd(Path(staging) / "dlfd", out)
        print(f"wrote {written}")
    return written
