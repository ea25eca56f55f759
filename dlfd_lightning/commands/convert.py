"""``convert``: rewrite a checkpoint of an older format in the current one."""

from __future__ import annotations

from collections.abc import Sequence

from dlfd_lightning.core.cli_errors import CommandParser
from dlfd_lightning.io.convert import convert_checkpoint


def run(args: Sequence[str]) -> None:
    """``convert``: rewrite a checkpoint of an older format in the current one."""
    parser = CommandParser(
        prog="python -m dlfd_lightning convert",
        description="Rewrite a dlfd_lightning checkpoint of format 1 or 2 in the current format (same predictions).",
    )
    parser.add_argument("source", help="the old checkpoint (kept)")
    parser.add_argument("target", help="the new checkpoint to write (must not exist)")
    ns = parser.parse_args(list(args))
    print(f"wrote {convert_checkpoint(ns.source, ns.target)}")
