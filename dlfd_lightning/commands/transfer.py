"""``transfer``: a trained model on camera views it was not trained on."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dlfd_lightning.core.cli_errors import CommandParser
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.datamodules.settings import group_settings
from dlfd_lightning.io.checkpoints import load_task, read_checkpoint
from dlfd_lightning.io.format import ZOO_PREFIX


def run(args: Sequence[str]) -> None:
    """``transfer``: a trained model on new camera views, zero-shot, fine-tuned on k of their trials, from scratch."""
    import yaml
    from jsonargparse import ArgumentParser as DataParser

    from dlfd_lightning.apps.transfer import run as transfer
    from dlfd_lightning.io import zoo
    from dlfd_lightning.io.pretrained import load_pretrained
    from dlfd_lightning.training.cli import group_flags

    parser = CommandParser(
        prog="python -m dlfd_lightning transfer",
        description=(
            "Score a trained model on camera views it was not trained on: zero-shot, fine-tuned with k trials of "
            "them in each mode, trained from scratch on the same k trials, beside the baselines; one table "
            "(transfer.md, transfer.csv, transfer.png in --out). Every --data.* option of fit applies; the data "
            "settings default to the entry's config.yaml (or the checkpoint's own)."
        ),
        epilog="e.g. python -m dlfd_lightning transfer --from zoo:fcnn_dlfd_p1 --data.source.views '[p2_left]' "
        "--view_map '{p2_left: p1_left}' --data.source.root ../shared/d-lfd",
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
        source = load_pretrained(ns.source)
        defaults = zoo.zoo_dir() / zoo.get_weights(ns.source).name / "config.yaml"
        base = _data_section(Path(ns.config) if ns.config else defaults)
    else:
        source = load_task(ns.source, "--from").eval()
        base = (
            _data_section(Path(ns.config))
            if ns.config
            else dict(read_checkpoint(ns.source, "--from").get("datamodule_hyper_parameters", {}))
        )
    # Lightning's own keys (_instantiator) dropped; the flat settings of earlier releases read in groups
    base = group_settings({k: v for k, v in base.items() if not k.startswith("_")}, f"the data settings of {ns.source}")
    modes = ns.modes if isinstance(ns.modes, list) else [ns.modes]
    for mode in (modes or ["all"]) if ns.k else ():
        try:  # before any run: a mode this task cannot fine-tune in is a usage error
            transfer.set_trainable(transfer.retarget(source, source.spec.views), mode)
        except ValueError as err:
            parser.error(f"--modes: {err}")
    data_parser = DataParser(prog="python -m dlfd_lightning transfer")
    data_parser.add_class_arguments(DLfDDataModule, "data")
    settings = {f"data.{key}": value for key, value in base.items() if not isinstance(value, dict)}  # the parser names
    settings |= {
        f"data.{group}.{k}": v for group, values in base.items() if isinstance(values, dict) for k, v in values.items()
    }
    data_parser.set_defaults(settings)
    data = data_parser.parse_args(group_flags(rest)).data.as_dict()

    def make_datamodule(split: Any) -> DLfDDataModule:
        if split is None:
            return DLfDDataModule.from_config(data)
        trials = {f"{name}_trials": list(split[name]) for name in ("train", "val", "test")}
        return DLfDDataModule.from_config({**data, "split": {**data["split"], **trials}})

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
