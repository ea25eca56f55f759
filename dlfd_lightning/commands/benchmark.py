"""``benchmark``: every row of a benchmark config under one protocol."""

from __future__ import annotations

from collections.abc import Sequence

from dlfd_lightning.core.cli_errors import CommandParser


def run(args: Sequence[str]) -> None:
    """``benchmark``: every row of a benchmark config under one protocol, each seed; results.csv, results.md, plots."""
    from dlfd_lightning.apps.benchmark.run import load_benchmark, run_benchmark
    from dlfd_lightning.commands.overrides import parse_overrides

    parser = CommandParser(
        prog="python -m dlfd_lightning benchmark",
        description=(
            "Train and test every row of a benchmark config (configs/benchmark/) with each seed under one set of "
            "rules, beside the three baselines; write results.csv, results.md (the paper's two tables, mean and "
            "spread over seeds) and plots/ to its out folder. Finished rows are kept; a killed run resumes."
        ),
        epilog="Any key of the config can be replaced: --out DIR, --seeds '[0]', --data.source.root ROOT, "
        "--trainer.max_epochs 1; --only '[F-CNN, GRU]' runs those rows alone.",
    )
    parser.add_argument("--config", required=True, help="a benchmark config, e.g. configs/benchmark/quick_dlfd.yaml")
    ns, rest = parser.parse_known_args(list(args))
    run_benchmark(load_benchmark(ns.config, parse_overrides(parser, rest)))
