"""``features``: build the frame and feature caches of a fit config, then stop."""

from __future__ import annotations

from collections.abc import Sequence

from dlfd_lightning.training.cli import build_cli


def run(args: Sequence[str]) -> None:
    """``features``: build the frame and feature caches of a config (``--data.frames.encoder_ckpt``), then stop.

    ``fit`` builds them too, in ``prepare_data``; this runs that step alone, e.g. once before a DDP run.
    It takes the same arguments as ``fit``.
    """
    cli = build_cli(args, run=False, parser_kwargs={"prog": "python -m dlfd_lightning features"})
    cli.datamodule.prepare_data()
