"""The LightningCLI of ``fit``, ``validate``, ``test`` and ``predict``: the model built for the data's spec.

``python -m dlfd_lightning fit|validate|test|predict`` runs :class:`DLfDCLI`; the benchmark and the ``features``
command build it too.
"""

from __future__ import annotations

import copy
import importlib
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from jsonargparse import get_loader, set_loader
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI, SaveConfigCallback
from lightning.pytorch.utilities import rank_zero_info

from dlfd_lightning.core.distributed import report_folder
from dlfd_lightning.core.errors import CheckpointError, DatasetError
from dlfd_lightning.core.quiet import silence_third_party_notices
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.datamodules.settings import FLAT_KEYS, group_settings
from dlfd_lightning.evaluation.online import ONLINE_KINDS, choose_online_rule
from dlfd_lightning.io.checkpoints import read_checkpoint, write_calibrated_checkpoint
from dlfd_lightning.io.format import ZOO_PREFIX
from dlfd_lightning.tasks.base import PoseTask
from dlfd_lightning.tasks.ensemble import EnsembleTask
from dlfd_lightning.tasks.kf_rmlp import KFRMLPTask
from dlfd_lightning.tasks.regression import CNNRegressionTask
from dlfd_lightning.tasks.sequence import RecurrentTask
from dlfd_lightning.tasks.settings import FLAT_KEYS as TASK_FLAT_KEYS
from dlfd_lightning.training.callbacks import PredictionWriter
from dlfd_lightning.training.cli_errors import ShortErrorParser
from dlfd_lightning.training.ensemble_training import train_ensemble
from dlfd_lightning.training.loggers import default_loggers, wants_default_loggers
from dlfd_lightning.training.predicting import predict_loader
from dlfd_lightning.training.progress import StderrProgressBar, wants_stderr_progress_bar
from dlfd_lightning.training.shipped import report_shipped

LIGHTNING_CKPT_NAMES = ("best", "last", "hpc", "registry")
"""Values of ``--ckpt_path`` that Lightning resolves itself rather than naming a file."""

PARSER_MODE = "dlfd_yaml"
"""jsonargparse's YAML, with a config's flat ``data`` and ``model`` sections (earlier releases) read in groups."""

SUBCOMMANDS = ("fit", "validate", "test", "predict")

MODEL_OPTIONS = "--model.init_args."
"""The prefix of a task's options on the command line."""

TASK_CLASSES: tuple[type[PoseTask], ...] = (CNNRegressionTask, RecurrentTask, KFRMLPTask, EnsembleTask)
"""The package's tasks, which a config may name by class name alone."""


def task_class(class_path: Any) -> type[PoseTask] | None:
    """The task class a config's ``model.class_path`` names (an import path or a class name), or None."""
    if not isinstance(class_path, str):
        return None
    module_name, _, name = class_path.rpartition(".")
    if not module_name:
        return next((c for c in TASK_CLASSES if c.__name__ == name), None)
    try:
        cls = getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError, ValueError):
        return None
    return cls if isinstance(cls, type) and issubclass(cls, PoseTask) else None


def group_model(model: Any, where: str = "the config: model") -> Any:
    """A ``model`` section checked for the flat ``init_args`` of 0.x (an ensemble member's too): an error naming each.

    See :func:`~dlfd_lightning.tasks.settings.group_hparams`; anything else is returned as it is.
    """
    if not isinstance(model, dict) or not isinstance(model.get("init_args"), dict):
        return model
    cls = task_class(model.get("class_path"))
    if cls is None:
        return model
    return {**model, "init_args": cls.group_hparams(model["init_args"], f"{where}.init_args")}


def group_config(config: Any, where: str = "the config") -> Any:
    """A config whose ``data`` and ``model`` sections (also under a subcommand) are grouped; a flat key is an error.

    See :func:`~dlfd_lightning.datamodules.settings.group_settings` and :func:`group_model`; anything else is
    returned as it is.
    """
    if not isinstance(config, dict):
        return config
    config = dict(config)
    if isinstance(config.get("data"), dict) and any(key in FLAT_KEYS for key in config["data"]):
        config["data"] = group_settings(config["data"], f"{where}: data")
    if "model" in config:
        config["model"] = group_model(config["model"], f"{where}: model")
    for name in SUBCOMMANDS:
        if isinstance(config.get(name), dict):
            config[name] = group_config(config[name], where)
    return config


def refuse_flat_flags(args: Sequence[str]) -> None:
    """Check a command line for the flat options of 0.x (``--data.root X``, ``--model.init_args.backbone X``).

    Raises:
        DatasetError: For a flat option, naming its grouped form (``--data.source.root``): 1.0 removed them.
    """
    moves = []
    for arg in args:
        flag = arg.partition("=")[0]
        key, option = flag.removeprefix("--data."), flag.removeprefix(MODEL_OPTIONS)
        if flag.startswith("--data.") and key in FLAT_KEYS:
            moves.append(f"{flag} as --data.{'.'.join(FLAT_KEYS[key])}")
        elif flag.startswith(MODEL_OPTIONS) and option in TASK_FLAT_KEYS:
            moves.append(f"{flag} as {MODEL_OPTIONS}{'.'.join(TASK_FLAT_KEYS[option])}")
    if moves:
        raise DatasetError(f"the flat options of 0.x were removed in 1.0: write {', '.join(moves)}")


_yaml = get_loader("yaml")
set_loader(PARSER_MODE, lambda text: group_config(_yaml(text)))


class DLfDCLI(LightningCLI):
    """LightningCLI whose model is built for the data's :class:`~dlfd_lightning.core.spec.DataSpec`.

    ``fit`` of an :class:`~dlfd_lightning.tasks.ensemble.EnsembleTask` trains its members one after another
    (see :mod:`~dlfd_lightning.training.ensemble_training`); ``predict`` writes its CSV unless told where already.
    """

    _fitted_checkpoint: str = ""

    def init_parser(self, **kwargs: Any) -> LightningArgumentParser:
        """Lightning's parser, reading configs in :data:`PARSER_MODE` (a flat section of 0.x: an error, named)."""
        kwargs.setdefault("parser_mode", PARSER_MODE)
        return super().init_parser(**kwargs)

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        """Link the DataModule's spec into the model (a config never repeats a shape); add ``--test_after_fit``."""
        parser.link_arguments("data.spec", "model.init_args.spec", apply_on="instantiate")
        parser.add_argument(
            "--test_after_fit",
            type=bool,
            default=False,
            help="after fit, score the best checkpoint on the validation and the test trials, beside the baselines",
        )
        parser.add_argument(
            "--online",
            type=str,
            default="none",
            help="the online rule shipped with the model, its settings chosen on the validation trials after fit "
            f"(with test_after_fit): one of {', '.join(ONLINE_KINDS)} (gate: toward last_command as the trial's "
            "record falls behind; adapt: the correction re-weighted on the trial's record; adapt_offset: and shifted "
            "by a steady offset; adapt_gate, adapt_offset_gate: then gated)",
        )

    def parse_arguments(self, parser: LightningArgumentParser, args: Any) -> None:
        """Parse, then read ``--ckpt_path`` once here, so a bad file is one clear message, not a traceback.

        Lightning reads the file next (for its hyperparameters, then its weights); a damaged, foreign or
        old checkpoint would fail there with an unpickling or argument error. A flat option or section of 0.x
        (``--data.root``) is an error naming its grouped form.
        """
        if args is None or isinstance(args, (list, tuple)):
            args = list(sys.argv[1:] if args is None else args)
            refuse_flat_flags(args)
        elif isinstance(args, dict):
            args = group_config(args, "the arguments")
        with warnings.catch_warnings():
            # the package passes the arguments after its own subcommand on purpose: not the mistake Lightning warns of
            warnings.filterwarnings("ignore", message="LightningCLI's args parameter")
            super().parse_arguments(parser, args)
        subcommand = self.config.get("subcommand")
        online = self.config[subcommand].get("online") if subcommand else None
        if online is not None and online not in ONLINE_KINDS:
            raise CheckpointError(f"--online {online!r}: give one of {', '.join(ONLINE_KINDS)}")
        ckpt_path = self.config[subcommand].get("ckpt_path") if subcommand else None
        if ckpt_path and str(ckpt_path).startswith(ZOO_PREFIX):
            raise CheckpointError(
                f"--ckpt_path {ckpt_path}: a zoo entry holds weights, not a training state; start from it with "
                f"--model.init_args.init_from {ckpt_path}"
            )
        if ckpt_path and ckpt_path not in LIGHTNING_CKPT_NAMES:
            read_checkpoint(ckpt_path, "ckpt_path")

    def instantiate_trainer(self, **kwargs: Any) -> pl.Trainer:
        """Lightning's trainer, with TensorBoard and CSV loggers where the config sets none.

        See :mod:`~dlfd_lightning.training.loggers`.
        """
        settings = self._get(self.config_init, "trainer", default={})
        configured = settings.get("callbacks") or []
        configured = configured if isinstance(configured, list) else [configured]
        defaults = list(self.trainer_defaults.get("callbacks") or [])
        if wants_stderr_progress_bar(settings, [*configured, *defaults]):  # stdout keeps the results alone
            self.trainer_defaults["callbacks"] = [*defaults, StderrProgressBar()]
        if "logger" not in kwargs and wants_default_loggers(settings.get("logger")):
            kwargs["logger"] = default_loggers(settings.get("default_root_dir") or Path.cwd())
        return super().instantiate_trainer(**kwargs)

    def fit(self, model: pl.LightningModule, **kwargs: Any) -> None:
        """``Trainer.fit``; for an ensemble, its members one by one, then its one checkpoint.

        Raises:
            CheckpointError: For ``--ckpt_path`` with an ensemble (it resumes member by member by itself).
        """
        if not isinstance(model, EnsembleTask):
            self.trainer.fit(model, **kwargs)
            return
        if kwargs.get("ckpt_path"):
            raise CheckpointError(
                "an ensemble resumes member by member from its folder: run the same fit command again, without "
                "--ckpt_path"
            )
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
        if wants_stderr_progress_bar(settings, settings["callbacks"]):
            settings["callbacks"].append(StderrProgressBar())
        if isinstance(settings.get("logger"), (pl.loggers.Logger, list)):
            settings["logger"] = copy.deepcopy(settings["logger"])
        elif wants_default_loggers(settings.get("logger")):
            settings["logger"] = default_loggers(folder)
        settings["default_root_dir"] = str(folder)
        return self.trainer_class(**settings)

    def after_fit(self) -> None:
        """Score the best (else the last) weights on the validation, then the test trials (``test_after_fit``).

        Both tables are printed and written beside the logs (``val_metrics.json``, ``test_metrics.json``). A
        model with a band (KF-RMLP, an ensemble) first calibrates it on the validation trials and writes the
        calibrated copy of the checkpoint (``<name>-calibrated.ckpt``), which the tables then score. With
        ``--online KIND`` the online rule's settings are chosen on the validation trials too, kept in that copy,
        and the shipped predictor (the model with its rule) is scored beside the model on both stages.
        """
        settings = self.config["fit"]
        online = str(settings.get("online") or "none")
        if not settings.get("test_after_fit"):
            if online != "none":
                rank_zero_info(f"--online {online} is chosen on the validation trials after fit: set test_after_fit")
            self._say_run_folder()
            return
        callback = self.trainer.checkpoint_callback
        best = self._fitted_checkpoint or (getattr(callback, "best_model_path", "") if callback is not None else "")
        model = self.model
        bands = getattr(model, "bands", None)
        # verbose=False: the package prints its own table of every predictor; Lightning's would repeat it
        if bands is not None:
            bands.fit_on_validation = True
            self.trainer.validate(model, datamodule=self.datamodule, ckpt_path=best or None, verbose=False)
        elif online != "none" and best:
            model.load_state_dict(read_checkpoint(best)["state_dict"])  # the rule is chosen for the weights scored
        if online != "none":
            rule = choose_online_rule(predict_loader(model, self.datamodule.val_dataloader()), online)
            model.online_settings.store(rule)
            rank_zero_info(f"online rule chosen on the validation trials: {rule.describe()}")
        if best and (bands is not None or online != "none"):  # else (a fast_dev_run, say) scored in memory
            parts = {"online_settings.": model.online_settings, **({"bands.": bands} if bands is not None else {})}
            best = str(write_calibrated_checkpoint(best, parts))
            rank_zero_info(f"wrote {best}: the band and the online rule chosen on the validation trials")
        self.trainer.validate(model, datamodule=self.datamodule, ckpt_path=best or None, verbose=False)
        tested = bool(getattr(self.datamodule, "splits", {}).get("test", True))  # a model to deploy may have none
        if tested:
            self.trainer.test(model, datamodule=self.datamodule, ckpt_path=best or None, verbose=False)
        self._report_shipped(model, ("val", "test") if tested else ("val",))
        self._say_run_folder()

    def after_test(self) -> None:
        """A model with an online rule: its shipped row on the test trials, beside the model and the baselines."""
        self._report_shipped(self.model, ("test",))
        self._say_run_folder()

    def after_validate(self) -> None:
        """Say where the tables went."""
        self._say_run_folder()

    def _say_run_folder(self) -> None:
        """The run's last line: the folder it wrote (its logs, tables, plots and checkpoints)."""
        folder = report_folder(self.trainer)
        if folder is not None:
            rank_zero_info(f"run folder: {folder}")

    def _report_shipped(self, model: Any, stages: Sequence[str]) -> None:
        if model.online_rule().kind == "none":
            return
        loaders = {"val": self.datamodule.val_dataloader, "test": self.datamodule.test_dataloader}
        report_shipped(model, {stage: loaders[stage]() for stage in stages}, report_folder(self.trainer))

    def before_predict(self) -> None:
        """Write the predictions to ``<log dir>/predictions.csv`` unless a PredictionWriter is configured."""
        callbacks: list[pl.Callback] = self.trainer.callbacks  # type: ignore[attr-defined]
        if not any(isinstance(c, PredictionWriter) for c in callbacks):
            callbacks.append(PredictionWriter())

    def after_predict(self) -> None:
        """Say where the predictions went."""
        for callback in self.trainer.callbacks:  # type: ignore[attr-defined]
            if isinstance(callback, PredictionWriter) and callback.written is not None:
                splits = getattr(self.datamodule, "splits", {})
                wrote = ", ".join(f"{name} (trials {splits.get(name)})" for name in self.datamodule.split.predict)
                rank_zero_info(f"wrote {callback.written}: one row per window and horizon step of {wrote}")


def build_cli(args: Sequence[str] | None, run: bool = True, **kwargs: Any) -> DLfDCLI:
    """The package's :class:`DLfDCLI` over every task and the DLfDDataModule.

    Args:
        args: The command line after ``python -m dlfd_lightning`` (``fit --config ...``); None reads ``sys.argv``.
        run: Run the subcommand (else only parse and instantiate: ``args`` then has no subcommand).
        **kwargs: Further LightningCLI arguments (``save_config_kwargs``, ``trainer_defaults``, ...).
    """
    silence_third_party_notices()
    kwargs.setdefault("save_config_kwargs", {"overwrite": True})  # a rerun in the same folder replaces its config
    kwargs.setdefault("parser_kwargs", {"prog": "python -m dlfd_lightning"})  # not __main__.py
    kwargs.setdefault("parser_class", ShortErrorParser)  # an error in three lines, not the usage's hundred
    return DLfDCLI(
        PoseTask,
        DLfDDataModule,
        subclass_mode_model=True,
        args=None if args is None else list(args),
        run=run,
        **kwargs,
    )
