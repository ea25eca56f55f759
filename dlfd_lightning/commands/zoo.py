"""``zoo``: list, show, verify and export the model zoo's entries."""

from __future__ import annotations

import json
from collections.abc import Sequence

from dlfd_lightning.core.cli_errors import CommandParser
from dlfd_lightning.io.checkpoints import load_task


def run(args: Sequence[str]) -> None:
    """``zoo``: list the zoo's entries, show one, verify their files, or export a checkpoint as an entry."""
    from dlfd_lightning.io import zoo

    parser = CommandParser(prog="python -m dlfd_lightning zoo", description="The model zoo (zoo/).")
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
        from dlfd_lightning.io.pretrained import load_pretrained

        # what the entry ships besides its weights: the online rule every reader applies (see evaluation.online)
        print(f"{'online':<12} {load_pretrained(ns.name).online_rule().describe()}")
    elif ns.action == "verify":
        for name in [ns.name] if ns.name else zoo.list_pretrained():
            print(f"{name}: ok, {zoo.verify(name)}")
    else:
        task = load_task(ns.checkpoint)
        path, digest = zoo.save_entry(task, ns.folder)
        reference = path.with_name(zoo.CHECK_FILE)
        reference.write_text(json.dumps({"poses": zoo.check_output(task.eval())}, indent=1) + "\n")
        print(f"wrote {path} and {reference}\nsha256 {digest}")
