"""``plot``: the error against horizon of several runs in one PNG."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from dlfd_lightning.core.cli_errors import CommandParser


def run(args: Sequence[str]) -> None:
    """``plot``: the error against horizon of several runs in one PNG (e.g. a model and its image ablation)."""
    from dlfd_lightning.evaluation.plots import plot_runs_by_horizon

    parser = CommandParser(
        prog="python -m dlfd_lightning plot",
        description=(
            "Plot the mean position error against horizon step of runs with --data.windows.horizon > 1: the first "
            "run's model and baselines, and the model of every further run."
        ),
    )
    parser.add_argument("--out", required=True, help="the PNG to write")
    parser.add_argument(
        "runs", nargs="+", metavar="NAME=FILE", help="a label and a <stage>_metrics_by_step.json of a run's log folder"
    )
    parser.add_argument("--title", default="", help="the figure's title")
    ns = parser.parse_args(list(args))
    runs: dict[str, Path] = {}
    for item in ns.runs:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            parser.error(f"runs are NAME=FILE, got {item!r}")
        runs[name] = Path(path)
    print(f"wrote {plot_runs_by_horizon(runs, ns.out, title=ns.title)}")
