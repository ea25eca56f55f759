"""Command line: ``python -m dlfd_lightning SUBCOMMAND``.

Lightning's ``fit``, ``validate``, ``test`` and ``predict``, and the package's own ``synth``, ``features``,
``convert``, ``plot``, ``zoo``, ``transfer`` and ``benchmark``.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI, SaveConfigCallback
from lightning.pytorch.utilities import rank_zero_info

from dlfd_lightning.core.errors import CheckpointError, DatasetError
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.io.checkpoints import load_task, read_checkpoint, write_calibrated_checkpoint
from dlfd_lightning.io.convert import convert_checkpoint
from dlfd_lightning.io.format import ZOO_PREFIX
from dlfd_lightning.tasks.base import PoseTask
from dlfd_lightning.training.callbacks import PredictionWriter

LIGHTNING_CKPT_NAMES = ("best", "last", "hpc", "registry")
"""Values of ``--ckpt_path`` that Lightning resolves itself rather than naming a file."""


class DLfDCLI(LightningCLI):
    """LightningCLI whose model is built for the data's :class:`~dlfd_lightning.core.spec.DataSpec`.

    ``fit`` of an :class:`~dlfd_lightning.tasks.ensemble.EnsembleTask` trains its members one after another
    (see :mod:`~dlfd_lightning.training.ensemble_training`); ``predict`` writes its CSV unless told where already.
    """

    _fitted_checkpoint: str = ""

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        """Link the DataModule's spec into the model (a config never repeats a shape); add ``--test_after_fit``."""
        parser.link_arguments("data.spec", "model.init_args.spec", apply_on="instantiate")
        parser.add_argument(
            "--test_after_fit",
            type=bool,
            default=False,
            help="after fit, score the best checkpoint on the validation and the test trials, beside the baselines",
        )

    def parse_arguments(self, parser: LightningArgumentParser, args: Any) -> None:
        """Parse, then read ``--ckpt_path`` once here, so a bad file is one clear message, not a traceback.

        Lightning reads the file next (for its hyperparameters, then its weights); a damaged, foreign or
        old checkpoint would fail there with an unpickling or argument error.
        """
        super().parse_arguments(parser, args)
        subcommand = self.config.get("subcommand")
        ckpt_path = self.config[subcommand].get("ckpt_path") if subcommand else None
        if ckpt_path and str(ckpt_path).startswith(ZOO_PREFIX):
            raise CheckpointError(
                f"--ckpt_path {ckpt_path}: a zoo entry holds weights, not a training state; start from it with "
                f"--model.init_args.init_from {ckpt_path}"
            )
        if ckpt_path and ckpt_path not in LIGHTNING_CKPT_NAMES:
            read_checkpoint(ckpt_path, "ckpt_path")

    def fit(self, model: pl.LightningModule, **kwargs: Any) -> None:
        """``Trainer.fit``; for an ensemble, its members one by one, then its one checkpoint.

        Raises:
            CheckpointError: For ``--ckpt_path`` with an ensemble (it resumes member by member by itself).
        """
        from dlfd_lightning.tasks.ensemble import EnsembleTask

        if not isinstance(model, EnsembleTask):
            self.trainer.fit(model, **kwargs)
            return
        if kwargs.get("ckpt_path"):
            raise CheckpointError(
                "an ensemble resumes member by member from its folder: run the same fit command again, without "
                "--ckpt_path"
            )
        from dlfd_lightning.training.ensemble_training import train_ensemble

        folder = Path(self.trainer.default_root_dir) / "ensemble"
        path = train_ensemble(model, self.datamodule, self._member_trainer, folder)
        self._fitted_checkpoint = str(path)
        rank_zero_info(f"wrote {path}: the ensemble of {len(model.members)} members")

    def _member_trainer(self, k: int, folder: Path) -> pl.Trainer:
        """A fresh Trainer of the configured settings for ensemble member ``k``, writing under ``folder``."""
        settings = dict(self._get(self.config_init, "trainer", default={}))
        callbacks = settings.get("callbacks") or []
        callbacks = callbacks if isinstance(callbacks, list) else [callbacks]
        # copies: a callback (ModelCheckpoint, EarlyStopping) keeps its state, which is one member's
        settings["callbacks"] = [copy.deepcopy(c) for c in callbacks if not isinstance(c, SaveConfigCallback)]
        if isinstance(settings.get("logger"), (pl.loggers.Logger, list)):
            settings["logger"] = copy.deepcopy(settings["logger"])
        settings["default_root_dir"] = str(folder)
        return self.trainer_class(**settings)

    def after_fit(self) -> None:
        """Score the best (else the last) weights on the validation, then the test trials (``test_after_fit``).

        Both tables are printed and written beside the logs (``val_metrics.json``, ``test_metrics.json``). A
        model with a band (KF-RMLP, an ensemble) first calibrates it on the validation trials and writes the
        calibrated copy of the checkpoint (``<name>-calibrated.ckpt``), which the tables then score.
        """
        if not self.config["fit"].get("test_after_fit"):
            return
        callback = self.trainer.checkpoint_callback
        best = self._fitted_checkpoint or (getattr(callback, "best_model_path", "") if callback is not None else "")
        model = self.model
        bands = getattr(model, "bands", None)
        # verbose=False: the package prints its own table of every predictor; Lightning's would repeat it
        if bands is not None:
            bands.fit_on_validation = True
            self.trainer.validate(model, datamodule=self.datamodule, ckpt_path=best or None, verbose=False)
            if best:  # else (a fast_dev_run, say) the weights in memory are scored, calibrated in memory
                best = str(write_calibrated_checkpoint(best, bands))
                rank_zero_info(f"wrote {best}: the band calibrated on the validation trials")
        self.trainer.validate(model, datamodule=self.datamodule, ckpt_path=best or None, verbose=False)
        self.trainer.test(model, datamodule=self.datamodule, ckpt_path=best or None, verbose=False)

    def before_predict(self) -> None:
        """Write the predictions to ``<log dir>/predictions.csv`` unless a PredictionWriter is configured."""
        callbacks: list[pl.Callback] = self.trainer.callbacks  # type: ignore[attr-defined]
        if not any(isinstance(c, PredictionWriter) for c in callbacks):
            callbacks.append(PredictionWriter())

    def after_predict(self) -> None:
        """Say where the predictions went."""
        for callback in self.trainer.callbacks:  # type: ignore[attr-defined]
            if isinstance(callback, PredictionWriter) and callback.written is not None:
                rank_zero_info(f"wrote {callback.written}: one row per window and horizon step")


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


def features_main(args: Sequence[str]) -> None:
    """``features``: build the frame and feature caches of a config (``--data.encoder_ckpt``), then stop.

    ``fit`` builds them too, in ``prepare_data``; this runs that step alone, e.g. once before a DDP run.
    It takes the same arguments as ``fit``.
    """
    cli = DLfDCLI(PoseTask, DLfDDataModule, subclass_mode_model=True, args=list(args), run=False)
    cli.datamodule.prepare_data()


def convert_main(args: Sequence[str]) -> None:
    """``convert``: rewrite a checkpoint of an older format in the current one."""
    parser = argparse.ArgumentParser(
        prog="python -m dlfd_lightning convert",
        description="Rewrite a dlfd_lightning checkpoint of format 1 or 2 in the current format (same predictions).",
    )
    parser.add_argument("source", help="the old checkpoint (kept)")
    parser.add_argument("target", help="the new checkpoint to write (must not exist)")
    ns = parser.parse_args(list(args))
    print(f"wrote {convert_checkpoint(ns.source, ns.target)}")


def plot_main(args: Sequence[str]) -> None:
    """``plot``: the error against horizon of several runs in one PNG (e.g. a model and its image ablation)."""
    from dlfd_lightning.evaluation.plots import plot_runs_by_horizon

    parser = argparse.ArgumentParser(
        prog="python -m dlfd_lightning plot",
        description=(
            "Plot the mean position error against horizon step of runs with --data.horizon > 1: the first run's "
            "model and baselines, and the model of every further run."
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


def zoo_main(args: Sequence[str]) -> None:
    """``zoo``: list the zoo's entries, show one, verify their files, or export a checkpoint as an entry."""
    from dlfd_lightning.io import zoo

    parser = argparse.ArgumentParser(prog="python -m dlfd_lightning zoo", description="The model zoo (zoo/).")
    sub = parser.add_subparsers(dest="action", required=True)
    sub.add_parser("list", help="one line per entry")
    show = sub.add_parser("show", help="everything the registry records of an entry")
    show.add_argument("name")
    check = sub.add_parser("verify", help="check every entry's (or one's) sha256")
    check.add_argument("name", nargs="?")
    export = sub.add_parser("export", help="write a task checkpoint as <folder>/weights.safetensors")
    export.add_argument("checkpoint", help="a task checkpoint (best.ckpt, ensemble-calibrated.ckpt, ...)")
    export.add_argument("folder", help="the entry's folder, e.g. zoo/NAME")
    ns = parser.parse_args(list(args))
    if ns.action == "list":
        for name in zoo.list_pretrained():
            w = zoo.get_weights(name)
            reads = f" features of {w.encoder}" if w.encoder else ""
            print(f"{name:<28} {w.task_class.rpartition('.')[2]:<18} views {list(w.views)} window {w.window} "
                  f"horizon {w.horizon}{reads}")  # fmt: skip
    elif ns.action == "show":
        w = zoo.get_weights(ns.name)
        for key, value in vars(w).items():
            print(f"{key:<12} {value}")
        print(f"{'path':<12} {zoo.zoo_dir() / w.file}")
    elif ns.action == "verify":
        for name in [ns.name] if ns.name else zoo.list_pretrained():
            print(f"{name}: ok, {zoo.verify(name)}")
    else:
        task = load_task(ns.checkpoint)
        path, digest = zoo.save_entry(task, ns.folder)
        reference = path.with_name(zoo.CHECK_FILE)
        reference.write_text(json.dumps({"poses": zoo.check_output(task.eval())}, indent=1) + "\n")
        print(f"wrote {path} and {reference}\nsha256 {digest}")


def transfer_main(args: Sequence[str]) -> None:
    """``transfer``: a trained model on new camera views, zero-shot, fine-tuned on k of their trials, from scratch."""
    import yaml
    from jsonargparse import ArgumentParser as DataParser

    from dlfd_lightning.apps import transfer
    from dlfd_lightning.io import zoo

    parser = argparse.ArgumentParser(
        prog="python -m dlfd_lightning transfer",
        description=(
            "Score a trained model on camera views it was not trained on: zero-shot, fine-tuned with k trials of "
            "them in each mode, trained from scratch on the same k trials, beside the baselines; one table "
            "(transfer.md, transfer.csv, transfer.png in --out). Every --data.* option of fit applies; the data "
            "settings default to the entry's config.yaml (or the checkpoint's own)."
        ),
        epilog="e.g. python -m dlfd_lightning transfer --from zoo:fcnn_dlfd_p1 --data.views '[p2_left]' "
        "--view_map '{p2_left: p1_left}' --data.root ../shared/d-lfd",
    )
    parser.add_argument("--from", dest="source", required=True, help="zoo:NAME or a task checkpoint")
    parser.add_argument("--config", help="a fit config whose data section is the new data's (default: the source's)")
    parser.add_argument(
        "--view_map", type=yaml.safe_load, default=None, help="{new view: model view, ...} when the views' names differ"
    )
    parser.add_argument("--k", type=yaml.safe_load, default=[1, 3, 10], help="training trials of the new views")
    parser.add_argument("--modes", type=yaml.safe_load, default=list(transfer.FINETUNE_MODES), help="fine-tune modes")
    parser.add_argument("--max_epochs", type=int, default=4, help="epochs of every fine-tune and scratch run")
    parser.add_argument("--patience", type=int, default=2, help="early stopping on the validation loss")
    parser.add_argument("--lr", type=float, default=1e-4, help="AdamW learning rate")
    parser.add_argument("--weight_decay", type=float, default=0.01, help="AdamW weight decay")
    parser.add_argument("--seed", type=int, default=0, help="seed of the trial draw and of every run")
    parser.add_argument("--accelerator", default="auto", help="Lightning accelerator")
    parser.add_argument("--out", default="outputs/transfer", help="folder of the rows, logs, table and plot")
    ns, rest = parser.parse_known_args(list(args))
    if not all(isinstance(k, int) for k in (ns.k if isinstance(ns.k, list) else [None])):
        parser.error(f"--k takes a list of whole numbers, e.g. '[1, 3, 10]', got {ns.k!r}")
    if ns.view_map is not None and not isinstance(ns.view_map, dict):
        parser.error(f"--view_map takes a mapping, e.g. '{{p2_left: p1_left}}', got {ns.view_map!r}")

    if str(ns.source).startswith(ZOO_PREFIX):
        source = zoo.load_pretrained(ns.source)
        defaults = zoo.zoo_dir() / zoo.get_weights(ns.source).name / "config.yaml"
        base = _data_section(Path(ns.config) if ns.config else defaults)
    else:
        source = load_task(ns.source, "--from").eval()
        base = (
            _data_section(Path(ns.config))
            if ns.config
            else dict(read_checkpoint(ns.source, "--from").get("datamodule_hyper_parameters", {}))
        )
    base = {k: v for k, v in base.items() if not k.startswith("_")}  # Lightning's own keys (_instantiator)
    modes = ns.modes if isinstance(ns.modes, list) else [ns.modes]
    for mode in (modes or ["all"]) if ns.k else ():
        try:  # before any run: a mode this task cannot fine-tune in is a usage error
            transfer.set_trainable(transfer.retarget(source, source.spec.views), mode)
        except ValueError as err:
            parser.error(f"--modes: {err}")
    data_parser = DataParser(prog="python -m dlfd_lightning transfer")
    data_parser.add_class_arguments(DLfDDataModule, "data")
    data_parser.set_defaults({f"data.{key}": value for key, value in base.items()})
    data = data_parser.parse_args(rest).data.as_dict()

    def make_datamodule(split: Any) -> DLfDDataModule:
        if split is None:
            return DLfDDataModule(**data)
        trials = {f"{name}_trials": list(split[name]) for name in ("train", "val", "test")}
        return DLfDDataModule(**{**data, **trials})

    transfer.run_transfer(
        source,
        make_datamodule,
        ns.out,
        view_map=ns.view_map,
        ks=ns.k,
        modes=modes,
        max_epochs=ns.max_epochs,
        patience=ns.patience,
        lr=ns.lr,
        weight_decay=ns.weight_decay,
        seed=ns.seed,
        accelerator=ns.accelerator,
    )


def _data_section(config: Path) -> dict[str, Any]:
    """The ``data`` section of a fit config.

    Raises:
        DatasetError: If the file is missing, not YAML, or has no data section.
    """
    import yaml

    try:
        content = yaml.safe_load(config.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise DatasetError(f"--config {config}: cannot read it ({err})") from err
    if not isinstance(content, dict) or not isinstance(content.get("data"), dict):
        raise DatasetError(f"--config {config}: not a fit config with a data section")
    return dict(content["data"])


def benchmark_main(args: Sequence[str]) -> None:
    """``benchmark``: every row of a benchmark config under one protocol, each seed; results.csv, results.md, plots."""
    import yaml

    from dlfd_lightning.apps.benchmark import load_benchmark, run_benchmark

    parser = argparse.ArgumentParser(
        prog="python -m dlfd_lightning benchmark",
        description=(
            "Train and test every row of a benchmark config (configs/benchmark/) with each seed under one set of "
            "rules, beside the three baselines; write results.csv, results.md (the paper's two tables, mean and "
            "spread over seeds) and plots/ to its out folder. Finished rows are kept; a killed run resumes."
        ),
        epilog="Any key of the config can be replaced: --out DIR, --seeds '[0]', --data.root ROOT, "
        "--trainer.max_epochs 1; --only '[F-CNN, GRU]' runs those rows alone.",
    )
    parser.add_argument("--config", required=True, help="a benchmark config, e.g. configs/benchmark/quick_dlfd.yaml")
    ns, rest = parser.parse_known_args(list(args))
    if len(rest) % 2 or not all(k.startswith("--") for k in rest[::2]):
        parser.error(f"overrides are --KEY VALUE pairs, got {rest}")
    pairs = zip(rest[::2], rest[1::2], strict=True)
    overrides = {key.removeprefix("--"): yaml.safe_load(value) for key, value in pairs}
    run_benchmark(load_benchmark(ns.config, overrides))


SUBCOMMANDS = {
    "synth": synth_main,
    "features": features_main,
    "convert": convert_main,
    "plot": plot_main,
    "zoo": zoo_main,
    "transfer": transfer_main,
    "benchmark": benchmark_main,
}


def main(args: Sequence[str] | None = None) -> None:
    """Run the command line; ``args`` defaults to ``sys.argv[1:]``."""
    argv = list(sys.argv[1:] if args is None else args)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        if argv and argv[0] in SUBCOMMANDS:
            SUBCOMMANDS[argv[0]](argv[1:])
            return
        DLfDCLI(
            PoseTask,
            DLfDDataModule,
            subclass_mode_model=True,
            args=argv,
            save_config_kwargs={"overwrite": True},
        )
    except (DatasetError, CheckpointError) as err:
        # bad input is the user's to fix: one clear paragraph, no traceback
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
