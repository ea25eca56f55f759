"""Command-line entry point: ``python -m dlfd_lightning fit|validate|test|predict|synth ...``."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from dlfd_lightning.data.errors import DatasetError
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.tasks.base import PoseTask

# What the data decides flows into the model, so a config never repeats it (and cannot contradict it).
LINKED = ("num_views", "in_chans", "state_dim", "calibration_dim", "window", "views", "image_size")


class DLfDCLI(LightningCLI):
    """LightningCLI with the data -> model links of this package."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        """Link the DataModule's shapes into the model's constructor."""
        for name in LINKED:
            parser.link_arguments(f"data.{name}", f"model.init_args.{name}", apply_on="instantiate")


def synth_main(args: Sequence[str]) -> None:
    """``synth``: write a synthetic dataset in the d-lfd layout."""
    from dlfd_lightning.data.synthetic import write_synthetic_dataset

    parser = argparse.ArgumentParser(
        prog="python -m dlfd_lightning synth",
        description="Write synthetic needle-insertion trials in the d-lfd layout (videos, Data.mat, calibration).",
    )
    parser.add_argument("--out", required=True, help="folder to create (must not exist or be empty)")
    parser.add_argument(
        "--trials", type=int, default=60, help="number of trials (default 60, the paper's size)"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (the output is deterministic)")
    parser.add_argument("--workers", type=int, default=2, help="processes that render trials in parallel")
    ns = parser.parse_args(list(args))
    write_synthetic_dataset(ns.out, trials=ns.trials, seed=ns.seed, workers=ns.workers, progress=True)


def main(args: Sequence[str] | None = None) -> None:
    """Run the command line; ``args`` defaults to ``sys.argv[1:]``."""
    argv = list(sys.argv[1:] if args is None else args)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if argv and argv[0] == "synth":
            synth_main(argv[1:])
            return
        DLfDCLI(
            PoseTask,
            DLfDDataModule,
            subclass_mode_model=True,
            args=argv,
            save_config_kwargs={"overwrite": True},
        )
    except DatasetError as err:
        # bad input is the user's to fix: one clear paragraph, no traceback
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
