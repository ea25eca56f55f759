"""``synth``: write a synthetic dataset in the d-lfd layout, or as a LeRobotDataset v3.0."""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path

from dlfd_lightning.core.cli_errors import CommandParser
from dlfd_lightning.core.errors import DatasetError


def run(args: Sequence[str]) -> None:
    """``synth``: write a synthetic dataset in the d-lfd layout, or as a LeRobotDataset v3.0."""
    from dlfd_lightning.data.synthetic.dataset import write_synthetic_dataset

    parser = CommandParser(
        prog="python -m dlfd_lightning synth",
        description="Write synthetic needle-insertion trials in the d-lfd layout (videos, Data.mat, calibration), "
        "or as a LeRobotDataset v3.0 (--format lerobot).",
    )
    parser.add_argument("--out", required=True, help="folder to create (must not exist or be empty)")
    parser.add_argument("--trials", type=int, default=60, help="number of trials (default 60, the paper's size)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (the output is deterministic)")
    parser.add_argument("--workers", type=int, default=2, help="processes that render trials in parallel")
    parser.add_argument(
        "--camera_offset",
        type=float,
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("AZIMUTH_DEG", "ELEVATION_DEG", "DISTANCE_MM"),
        help="move every camera pair by this much (camera poses the default rig never shows; default 0 0 0)",
    )
    parser.add_argument(
        "--format",
        choices=("dlfd", "lerobot"),
        default="dlfd",
        help="dlfd (default): the d-lfd layout; lerobot: a LeRobotDataset v3.0 of the same trials, every view",
    )
    ns = parser.parse_args(list(args))
    out = Path(ns.out)
    if ns.format == "lerobot" and out.exists():
        raise DatasetError(f"{out} exists; give a new folder (an export never writes over a dataset)")
    options = {"trials": ns.trials, "seed": ns.seed, "workers": ns.workers, "camera_offset": tuple(ns.camera_offset)}
    if ns.format == "dlfd":
        write_synthetic_dataset(out, progress=True, **options)
        return
    from dlfd_lightning.apps.lerobot.export import export_dlfd

    # the generator writes the d-lfd layout; the export reads it like the real release's, then it is dropped
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f".{out.name}-dlfd.", dir=out.parent) as staging:
        write_synthetic_dataset(Path(staging) / "dlfd", progress=True, **options)
        print(f"wrote {export_dlfd(Path(staging) / 'dlfd', out)}")
