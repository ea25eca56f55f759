"""The ``transfer`` command's setup: the source model, the new views' data settings, then :func:`run_transfer`.

The data settings default to the zoo entry's ``config.yaml`` (or the checkpoint's own), and every ``--data.*``
option of ``fit`` replaces them; :func:`transfer_from_options` checks the fine-tune modes before any run.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn, cast

import yaml

from dlfd_lightning.apps.transfer.retarget import retarget, set_trainable
from dlfd_lightning.apps.transfer.run import FINETUNE_MODES, run_transfer
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.datamodules.settings import group_settings
from dlfd_lightning.io.checkpoints import load_task, read_checkpoint
from dlfd_lightning.io.format import ZOO_PREFIX


@dataclasses.dataclass(frozen=True)
class TransferOptions:
    """The options of ``python -m dlfd_lightning transfer``, as its parser gives them (see its ``--help``).

    Attributes:
        source: ``zoo:NAME`` or a task checkpoint.
        config: A fit config whose data section is the new data's (None: the source's).
        view_map: ``{new view: model view}`` (see :func:`~dlfd_lightning.apps.transfer.retarget.map_views`).
        k: Numbers of training trials of the new views.
        modes: Fine-tune modes (a list, or one mode).
        max_epochs: Epochs of every fine-tune and scratch run.
        patience: Early stopping on the validation loss.
        lr: AdamW's learning rate.
        weight_decay: AdamW's weight decay.
        seed: Seed of the trial draw and of every run.
        accelerator: Lightning's accelerator.
        out: Folder of the rows, logs, table and plot.
    """

    source: str
    config: str | None = None
    view_map: Mapping[str, str] | None = None
    k: Sequence[int] = (1, 3, 10)
    modes: Sequence[str] | str = FINETUNE_MODES
    max_epochs: int = 4
    patience: int = 2
    lr: float = 1e-4
    weight_decay: float = 0.01
    seed: int = 0
    accelerator: str = "auto"
    out: str = "outputs/transfer"


def transfer_from_options(
    options: TransferOptions, data_flags: Sequence[str], usage_error: Callable[[str], NoReturn]
) -> None:
    """Load the source, read the new views' data settings and run :func:`run_transfer` with the options.

    Args:
        options: The command's options.
        data_flags: The ``--data.*`` flags of ``fit`` that replace the data settings.
        usage_error: Reports a usage error and exits (the parser's ``error``): a fine-tune mode the task
            cannot train in is one, refused before any run.
    """
    source, base = load_source(options.source, options.config)
    # the command passes what YAML read: one mode alone is a list of one (anything else fails as a mode)
    modes = cast(list[str], list(options.modes) if isinstance(options.modes, list | tuple) else [options.modes])
    for mode in (modes or ["all"]) if options.k else ():
        try:  # before any run: a mode this task cannot fine-tune in is a usage error
            set_trainable(retarget(source, source.spec.views), mode)
        except ValueError as err:
            usage_error(f"--modes: {err}")
    run_transfer(
        source,
        datamodule_factory(data_settings(base, data_flags)),
        options.out,
        view_map=options.view_map,
        ks=options.k,
        modes=modes,
        max_epochs=options.max_epochs,
        patience=options.patience,
        lr=options.lr,
        weight_decay=options.weight_decay,
        seed=options.seed,
        accelerator=options.accelerator,
    )


def load_source(source: str, config: str | None) -> tuple[Any, dict[str, Any]]:
    """The source task (eval mode) and its data settings, grouped: ``config``'s, else the entry's or checkpoint's.

    Raises:
        CheckpointError: If the source cannot be loaded.
        DatasetError: If the config cannot be read.
    """
    from dlfd_lightning.io import zoo
    from dlfd_lightning.io.pretrained import load_pretrained

    if str(source).startswith(ZOO_PREFIX):
        task = load_pretrained(source)
        defaults = zoo.zoo_dir() / zoo.get_weights(source).name / "config.yaml"
        base = data_section(Path(config) if config else defaults)
    else:
        task = load_task(source, "--from").eval()
        base = (
            data_section(Path(config))
            if config
            else dict(read_checkpoint(source, "--from").get("datamodule_hyper_parameters", {}))
        )
    # Lightning's own keys (_instantiator) dropped; the flat settings of earlier releases read in groups
    base = group_settings({k: v for k, v in base.items() if not k.startswith("_")}, f"the data settings of {source}")
    return task, base


def data_settings(base: Mapping[str, Any], flags: Sequence[str]) -> dict[str, Any]:
    """The data module's settings: ``base`` (grouped) as the defaults of ``fit``'s ``--data.*`` flags, ``flags`` set.

    Exits through jsonargparse's error (usage and status 2) for a flag ``fit`` does not take.
    """
    from jsonargparse import ArgumentParser as DataParser

    from dlfd_lightning.training.cli import refuse_flat_flags

    data_parser = DataParser(prog="python -m dlfd_lightning transfer")
    data_parser.add_class_arguments(DLfDDataModule, "data")
    settings = {f"data.{key}": value for key, value in base.items() if not isinstance(value, dict)}  # the parser names
    settings |= {
        f"data.{group}.{k}": v for group, values in base.items() if isinstance(values, dict) for k, v in values.items()
    }
    data_parser.set_defaults(settings)
    refuse_flat_flags(flags)
    data: dict[str, Any] = data_parser.parse_args(list(flags)).data.as_dict()
    return data


def datamodule_factory(data: Mapping[str, Any]) -> Callable[[Any], DLfDDataModule]:
    """What :func:`run_transfer` makes its data with: the configured split for None, else the one it is given."""

    def make_datamodule(split: Any) -> DLfDDataModule:
        if split is None:
            return DLfDDataModule.from_config(data)
        trials = {f"{name}_trials": list(split[name]) for name in ("train", "val", "test")}
        return DLfDDataModule.from_config({**data, "split": {**data["split"], **trials}})

    return make_datamodule


def data_section(config: Path) -> dict[str, Any]:
    """The ``data`` section of a fit config.

    Raises:
        DatasetError: If the file is missing, not YAML, or has no data section.
    """
    try:
        content = yaml.safe_load(config.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise DatasetError(f"--config {config}: cannot read it ({err})") from err
    if not isinstance(content, dict) or not isinstance(content.get("data"), dict):
        raise DatasetError(f"--config {config}: not a fit config with a data section")
    return dict(content["data"])
