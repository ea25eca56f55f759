"""Command-line entry point: ``python -m dlfd_lightning fit|validate|test|predict|synth|features ...``."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence

from lightning.pytorch.cli import LightningArgumentParser, LightningCLI

from dlfd_lightning.data.errors import DatasetError
from dlfd_lightning.data.features import checkpoint_features
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.tasks.base import PoseTask

# What the data decides flows into the model, so a config never repeats it (and cannot contradict it).
LINKED = ("num_views", "in_chans", "state_dim", "calibration_dim", "window", "views", "image_size")


def linked_feature_dim(encoder_ckpt: str | None) -> int:
    """Features per view that data with this ``encoder_ckpt`` serves (0: frames)."""
    return checkpoint_features(encoder_ckpt)[0]


def linked_encoder_hash(encoder_ckpt: str | None) -> str:
    """Identity of the encoder whose features data with this ``encoder_ckpt`` serves ("" : frames)."""
    return checkpoint_features(encoder_ckpt)[1]


# Which encoder's features the data serves (two-stage training), computed from data.encoder_ckpt. Only tasks
# that read features take these (RecurrentTask); jsonargparse skips a link whose target the chosen model class
# lacks. They are parse-time links on purpose: LightningCLI writes every *instantiation* link into the model's
# saved hyperparameters, skipped or not, and a CNNRegressionTask checkpoint holding feature_dim would no longer
# load (`test --ckpt_path`, load_from_checkpoint).
FEATURE_LINKED: dict[str, Callable[[str | None], object]] = {
    "feature_dim": linked_feature_dim,
    "encoder_hash": linked_encoder_hash,
}


class DLfDCLI(LightningCLI):
    """LightningCLI with the data -> model links of this package."""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        """Link the DataModule's shapes into the model's constructor; add ``--test_after_fit``."""
        for name in LINKED:
            parser.link_arguments(f"data.{name}", f"model.init_args.{name}", apply_on="instantiate")
        for name, compute in FEATURE_LINKED.items():
            parser.link_arguments("data.encoder_ckpt", f"model.init_args.{name}", compute_fn=compute, apply_on="parse")
        parser.add_argument(
            "--test_after_fit",
            type=bool,
            default=False,
            help="after fit, score the best checkpoint on the validation and the test trials, beside the baselines",
        )

    def after_fit(self) -> None:
        """Score the best (else the last) weights on the validation, then the test trials (``test_after_fit``).

        Both tables are printed and written beside the logs (``val_metrics.json``, ``test_metrics.json``).
        """
        if not self.config["fit"].get("test_after_fit"):
            return
        callback = self.trainer.checkpoint_callback
        best = getattr(callback, "best_model_path", "") if callback is not None else ""
        self.trainer.validate(self.model, datamodule=self.datamodule, ckpt_path=best or None)
        self.trainer.test(self.model, datamodule=self.datamodule, ckpt_path=best or None)


def synth_main(args: Sequence[str]) -> None:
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
    ns = parser.parse_args(list(args))
    write_synthetic_dataset(ns.out, trials=ns.trials, seed=ns.seed, workers=ns.workers, progress=True)


def features_main(args: Sequence[str]) -> None:
    """``features``: build the frame and feature caches of a config (``--data.encoder_ckpt``), then stop.

    ``fit`` builds them too, in ``prepare_data``; this runs that step alone, e.g. once before a DDP run.
    It takes the same arguments as ``fit``.
    """
    cli = DLfDCLI(PoseTask, DLfDDataModule, subclass_mode_model=True, args=list(args), run=False)
    cli.datamodule.prepare_data()


def main(args: Sequence[str] | None = None) -> None:
    """Run the command line; ``args`` defaults to ``sys.argv[1:]``."""
    argv = list(sys.argv[1:] if args is None else args)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if argv and argv[0] == "synth":
            synth_main(argv[1:])
            return
        if argv and argv[0] == "features":
            features_main(argv[1:])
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
