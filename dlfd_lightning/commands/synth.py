"""``synth``: write a synthetic dataset in the d-lfd layout, or as a LeRobotDataset v3.0."""

from __future__ import annotations

from collections.abc import Sequence

from dlfd_lightning.core.cli_errors import CommandParser


def run(args: Sequence[str]) -> None:
    """``synth``: write a synthetic dataset in the d-lfd layout, or as a LeRobotDataset v3.0."""
    from dlfd_lightning.apps.lerobot.synthetic import write_synthetic

    ns = _parser().parse_args(list(args))
    write_synthetic(ns.out, ns.format, ns.trials, ns.seed, ns.workers, ns.camera_offset)


def _parser() -> CommandParser:
    """The parser of ``synth``'s options."""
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
    return parser
