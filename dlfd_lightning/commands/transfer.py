"""``transfer``: a trained model on camera views it was not trained on."""

from __future__ import annotations

from collections.abc import Sequence

from dlfd_lightning.core.cli_errors import CommandParser


def run(args: Sequence[str]) -> None:
    """``transfer``: a trained model on new camera views, zero-shot, fine-tuned on k of their trials, from scratch."""
    from dlfd_lightning.apps.transfer.setup import TransferOptions, transfer_from_options

    parser = _parser()
    ns, rest = parser.parse_known_args(list(args))
    if not all(isinstance(k, int) for k in (ns.k if isinstance(ns.k, list) else [None])):
        parser.error(f"--k takes a list of whole numbers, e.g. '[1, 3, 10]', got {ns.k!r}")
    if ns.view_map is not None and not isinstance(ns.view_map, dict):
        parser.error(f"--view_map takes a mapping, e.g. '{{p2_left: p1_left}}', got {ns.view_map!r}")
    transfer_from_options(TransferOptions(**vars(ns)), rest, parser.error)


def _parser() -> CommandParser:
    """The parser of ``transfer``'s options; the ``--data.*`` flags of ``fit`` are left over."""
    import yaml

    from dlfd_lightning.apps.transfer import run as transfer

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
    return parser
