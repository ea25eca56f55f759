"""``export``: write a dataset or a model in another format.

``export lerobot``: a d-lfd folder as a LeRobotDataset v3.0; ``export onnx``: a model as ONNX graphs for
onnxruntime.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

from dlfd_lightning.core.cli_errors import CommandParser


def _ints(text: str) -> list[int]:
    """``1-3,7`` -> [1, 2, 3, 7]."""
    out: list[int] = []
    for part in text.split(","):
        first, dash, last = part.strip().partition("-")
        try:
            out += list(range(int(first), int(last) + 1)) if dash else [int(first)]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected trial numbers such as 1-3,7, got {text!r}") from None
    return out


def run(args: Sequence[str]) -> None:
    """``export lerobot``: a d-lfd folder as a LeRobotDataset v3.0; ``export onnx``: a model as ONNX graphs."""
    ns = _parser().parse_args(list(args))
    if ns.format == "onnx":
        from dlfd_lightning.apps.deploy.onnx_export import export_onnx_from

        export_onnx_from(ns.source, ns.out, ns.encoder_ckpt)
        return
    from dlfd_lightning.apps.lerobot.export import export_dlfd

    options = {k: getattr(ns, k) for k in ("views", "trials", "sync", "image_size", "state", "action", "history")}
    if options["views"] == ["none"]:
        options["views"] = []
    print(f"wrote {export_dlfd(ns.root, ns.out, **options)}")


def _parser() -> CommandParser:
    """The parser of ``export`` and its formats' subcommands."""
    parser = CommandParser(prog="python -m dlfd_lightning export", description=__doc__)
    formats = parser.add_subparsers(dest="format", required=True, metavar="FORMAT")
    _add_lerobot(formats)
    _add_onnx(formats)
    return parser


def _add_lerobot(formats: Any) -> None:
    """``export lerobot``'s parser and options."""
    lerobot = formats.add_parser(
        "lerobot",
        help="a d-lfd folder as a LeRobotDataset v3.0 (parquet + h264 mp4, one episode per trial)",
        description="Write a d-lfd folder (the real release or synthetic data) as a LeRobotDataset v3.0: one "
        "episode per trial, observation.state (both arms' poses and joints), action (Arm 2's commanded pose), "
        "observation.images.<view> (h264, 25 fps, the synchronised frames), observation.meta.* (calibration, "
        "target tracking, the trial number) and LeRobot's statistics.",
    )
    lerobot.add_argument("--root", required=True, help="the d-lfd folder (the one that holds Data/)")
    lerobot.add_argument("--out", required=True, help="the dataset folder to create (must not exist)")
    lerobot.add_argument(
        "--views", nargs="+",
        help="camera views to export (default: every view of the first trial; none: no video, a state-only export)",
    )  # fmt: skip
    lerobot.add_argument("--trials", type=_ints, help="trials to export, e.g. 1-40,45 (default: all)")
    lerobot.add_argument("--sync", default="auto", help="where the video sync offsets come from (default auto)")
    lerobot.add_argument(
        "--image_size", type=int, nargs=2, metavar=("HEIGHT", "WIDTH"),
        help="resize the frames to HEIGHT x WIDTH px, both even (default: the videos' own size)",
    )  # fmt: skip
    lerobot.add_argument(
        "--state", choices=["robot", "commands", "commands_start"], default="robot",
        help="observation.state: both arms' poses and joints (robot, the default: what the package reads back), "
        "the package's recipe state, Arm 2's velocity and its last 3 commands' offsets (commands), or that and Arm "
        "2's displacement since the trial's first sample (commands_start)",
    )  # fmt: skip
    lerobot.add_argument(
        "--action", choices=["command", "command_change", "command_from_start"], default="command",
        help="action: Arm 2's commanded pose (command, the default), its change since the last command, or the "
        "command minus the trial's first pose",
    )  # fmt: skip
    lerobot.add_argument(
        "--history", type=int, metavar="N",
        help="also write observation.environment_state: the state of the last N samples, oldest first, for a "
        "policy that sees one frame (default: none)",
    )  # fmt: skip


def _add_onnx(formats: Any) -> None:
    """``export onnx``'s parser and options."""
    onnx = formats.add_parser(
        "onnx",
        help="a zoo entry or task checkpoint as ONNX graphs that onnxruntime runs without torch",
        description="Write a model as an export folder: encoder.onnx (one sample's frames -> features), head.onnx "
        "(one window -> poses, their baseline and the band's std) and policy.json (data spec, view order, "
        "statistics, band calibration, versions). dlfd_lightning.apps.deploy.onnx_policy.OnnxPolicy steps it with "
        "numpy, OpenCV and onnxruntime.",
    )
    onnx.add_argument("--from", dest="source", required=True, help="zoo:NAME or a task checkpoint")
    onnx.add_argument("--out", required=True, help="the export folder to create (must not exist)")
    onnx.add_argument(
        "--encoder_ckpt", help="a checkpoint's encoder when it reads cached features (a zoo entry names its own)"
    )
