"""``zoo``: list, show, verify and export the model zoo's entries, and render their cards.

``list``, ``show``, ``verify`` and ``card`` read the entries' ``entry.json`` files and hash their weights: they
import no torch (an install for deployment may have none); only ``export`` loads a checkpoint.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from dlfd_lightning.core.cli_errors import CommandParser
from dlfd_lightning.core.errors import CheckpointError


def _parser() -> CommandParser:
    parser = CommandParser(prog="python -m dlfd_lightning zoo", description="The model zoo (zoo/).")
    sub = parser.add_subparsers(dest="action", required=True)
    sub.add_parser("list", help="one line per entry")
    show = sub.add_parser("show", help="everything the registry records of an entry")
    show.add_argument("name")
    check = sub.add_parser("verify", help="check every entry's (or one's) sha256")
    check.add_argument("name", nargs="?")
    card = sub.add_parser("card", help="write every entry's (or one's) README.md from its entry.json")
    card.add_argument("name", nargs="?")
    export = sub.add_parser("export", help="write a task checkpoint as <folder>/weights.safetensors and entry.json")
    export.add_argument("checkpoint", help="a task checkpoint (best.ckpt, ensemble-calibrated.ckpt, ...)")
    export.add_argument("folder", help="the entry's folder, e.g. zoo/NAME")
    return parser


def run(args: Sequence[str]) -> None:
    """``zoo``: list the zoo's entries, show one, verify their files, render their cards, or export a checkpoint."""
    from dlfd_lightning.io import zoo_registry as registry

    ns = _parser().parse_args(list(args))
    if ns.action == "list":
        for name in registry.list_pretrained():
            w = registry.get_weights(name)
            reads = f" features of {w.encoder}" if w.encoder else ""
            print(f"{name:<28} {w.task_class.rpartition('.')[2]:<18} views {list(w.views)} window {w.window} "
                  f"horizon {w.horizon}{reads}")  # fmt: skip
    elif ns.action == "show":
        w = registry.get_weights(ns.name)
        for key, value in vars(w).items():
            if key != "online":
                print(f"{key:<12} {value}")
        print(f"{'path':<12} {registry.zoo_dir() / w.file}")
        # what the entry ships besides its weights: the online rule every reader applies (see evaluation.online)
        print(f"{'online':<12} {w.online if w.online is not None else '(not recorded in its entry.json)'}")
    elif ns.action == "verify":
        from dlfd_lightning.io.zoo_verify import verify

        for name in [ns.name] if ns.name else registry.list_pretrained():
            print(f"{name}: ok, {verify(name)}")
    elif ns.action == "card":
        _write_cards(ns.name)
    else:
        _export(ns)


def _write_cards(name: str | None) -> None:
    """Render the cards of the zoo folder's entries (all, or ``name``'s) and say which changed."""
    from dlfd_lightning.io.zoo_cards import write_cards
    from dlfd_lightning.io.zoo_registry import read_entries, zoo_dir

    entries = read_entries(zoo_dir())
    if name is not None:
        if name not in entries:
            raise CheckpointError(f"{zoo_dir()} has no entry {name!r} (no {name}/entry.json)")
        entries = {name: entries[name]}
    changed = write_cards(zoo_dir(), entries)
    print(f"{len(entries)} cards, {len(changed)} rewritten" + "".join(f"\n  {path}" for path in changed))


def _export(ns: argparse.Namespace) -> None:
    """Write the checkpoint's weights, its check.json and its entry.json (a new one, or the old one updated)."""
    from dlfd_lightning.io.zoo_export import export_entry

    for line in export_entry(ns.checkpoint, ns.folder):
        print(line)
