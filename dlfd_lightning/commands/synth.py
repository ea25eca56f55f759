"""``synth``: write a synthetic dataset in the d-lfd layout."""

from __future__ import annotations

import argparse
from collections.abc import Sequence


def run(args: Sequence[str]) -> None:
    """``synth``: write a synthetic dataset in the d-lfd layout."""
    from dlfd_lightning.data.synthetic import write_synthetic_dataset

    parser = argparse.ArgumentParser(
        prog="python -m dlfd_lightning synth",
        description="Write synthetic needle-insertion trials in the d-lfd layout (videos, Data.mat, calibration).",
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
    ns = parser.parse_args(list(args))
    write_synthetic_dataset(
        ns.out,
        trials=ns.trials,
        seed=ns.seed,
        workers=ns.workers,
        progress=True,
        camera_offset=tuple(ns.camera_offset),
    )
