"""Command line: ``python -m dlfd_lightning SUBCOMMAND``; this module only dispatches.

Lightning's ``fit``, ``validate``, ``test`` and ``predict`` run :class:`~dlfd_lightning.training.cli.DLfDCLI`;
the package's own subcommands are the modules of :mod:`dlfd_lightning.commands`, each imported when it runs.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from typing import Any

from dlfd_lightning.core.cli_errors import short_error
from dlfd_lightning.core.errors import CheckpointError, DatasetError
from dlfd_lightning.core.optional import TRAINING_INSTALL, MissingDependency, missing_training_module
from dlfd_lightning.core.results import RESULTS_LOGGER

PROG = "python -m dlfd_lightning"

LIGHTNING_SUBCOMMANDS = {
    "fit": "train a model (the quickstart: fit --config configs/quickstart.yaml)",
    "validate": "score a checkpoint on the validation trials beside the baselines",
    "test": "score a checkpoint on the test trials beside the baselines",
    "predict": "write the predicted poses of every window (and their std) to predictions.csv",
}
"""LightningCLI's subcommands, run by :class:`~dlfd_lightning.training.cli.DLfDCLI`."""

SUBCOMMANDS = {
    "synth": "write a synthetic needle-insertion dataset in the d-lfd layout",
    "features": "build the frame and feature caches of a fit config, then stop",
    "export": "write a dataset or a model in another format",
    "convert": "rewrite a checkpoint of an older format in the current one",
    "plot": "draw the error against horizon of several runs in one PNG",
    "zoo": "list, show, verify, render (card) or export the model zoo's entries",
    "transfer": "score a trained model on new camera views: zero-shot, fine-tuned, from scratch",
    "benchmark": "train and test every row of a benchmark config under one protocol",
    "cv": "cross-validate a fit config by trial: out-of-fold errors per step and per trial, the worst trial",
}
"""The package's own subcommands: ``dlfd_lightning.commands.<name>.run(args)``."""

VERBS = {
    "export": {
        "lerobot": "a d-lfd folder as a LeRobotDataset v3.0",
        "onnx": "a model as ONNX graphs that onnxruntime steps without torch",
    },
    "zoo": {
        "list": "one line per entry",
        "show": "what the registry records of an entry, its online rule included",
        "verify": "check every entry's (or one's) sha256",
        "card": "write every entry's (or one's) README.md from its entry.json",
        "export": "write a task checkpoint as a zoo entry's weights and a starting entry.json",
    },
}
"""The sub-verbs of the subcommands that have them, listed under them in the top-level help."""


def usage() -> str:
    """The top-level help: every subcommand with one line."""
    width = max(map(len, [*LIGHTNING_SUBCOMMANDS, *SUBCOMMANDS])) + 2
    lines = [f"usage: {PROG} SUBCOMMAND [options]   ({PROG} SUBCOMMAND --help for its options)", ""]
    lines += ["Training and evaluation (LightningCLI):"]
    lines += [f"  {name:<{width}}{text}" for name, text in LIGHTNING_SUBCOMMANDS.items()]
    lines += ["", "Data, models and experiments:"]
    for name, text in SUBCOMMANDS.items():
        lines.append(f"  {name:<{width}}{text}")
        verbs = VERBS.get(name, {})
        verb_width = max(map(len, verbs), default=0) + 2
        lines += [f"      {name} {verb:<{verb_width}}{help_}" for verb, help_ in verbs.items()]
    lines += ["", f"  --version  print the package's version ({PROG} --version)"]
    return "\n".join(lines)


class _CurrentStreamHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """A handler that writes to whatever ``sys.<name>`` is when a record comes (redirected or captured)."""

    def __init__(self, name: str) -> None:
        self._stream_name = name  # "stdout" (the results) or "stderr" (everything else)
        super().__init__()
        self.setFormatter(logging.Formatter("%(message)s"))

    @property
    def stream(self) -> Any:
        """The current ``sys.stdout`` or ``sys.stderr``."""
        return getattr(sys, self._stream_name)

    @stream.setter
    def stream(self, value: Any) -> None:
        pass  # always the current stream


def _print_package_logs() -> None:
    """Print the package's INFO logs as plain lines on stderr, its results on stdout; leave the root logger alone.

    Configuring the root logger before Lightning is imported (it is imported only by the subcommand that needs
    it) would make Lightning log every line twice: through the root and through the handler it adds itself.
    """
    logger = logging.getLogger("dlfd_lightning")
    if not logger.handlers:
        handler = _CurrentStreamHandler("stderr")
        handler.addFilter(lambda record: not record.name.startswith(RESULTS_LOGGER))  # those go to stdout
        logger.addHandler(handler)
    results = logging.getLogger(RESULTS_LOGGER)
    if not results.handlers:
        results.addHandler(_CurrentStreamHandler("stdout"))
    logger.setLevel(logging.INFO)


def main(args: Sequence[str] | None = None) -> None:
    """Run the command line; ``args`` defaults to ``sys.argv[1:]``.

    Bad input (a :class:`~dlfd_lightning.core.errors.DatasetError` or
    :class:`~dlfd_lightning.core.errors.CheckpointError`) is printed as one paragraph and exits with 2.
    """
    argv = list(sys.argv[1:] if args is None else args)
    _print_package_logs()
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return
    if argv[0] in ("-V", "--version"):
        from dlfd_lightning import __version__  # both distributions (training, runtime) carry the same

        print(f"dlfd_lightning {__version__}")
        return
    try:
        if argv[0] in SUBCOMMANDS:
            importlib.import_module(f"dlfd_lightning.commands.{argv[0]}").run(argv[1:])
        elif argv[0] in LIGHTNING_SUBCOMMANDS or argv[0].startswith("-"):  # LightningCLI's own options too
            from dlfd_lightning.training.cli import build_cli

            build_cli(argv)
        else:
            known = [*LIGHTNING_SUBCOMMANDS, *SUBCOMMANDS]
            message = f"invalid choice: {argv[0]!r} (choose from {', '.join(repr(k) for k in known)})"
            print(short_error(argparse.Namespace(prog=PROG), message), file=sys.stderr)
            raise SystemExit(2)
    except (DatasetError, CheckpointError, MissingDependency) as err:
        # bad input is the user's to fix: one clear paragraph, no traceback
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    except ModuleNotFoundError as err:
        missing = missing_training_module(err)
        if missing is None:
            raise
        # the runtime install (dlfd-lightning-runtime) runs the ONNX policy and zoo list/show/verify only
        print(f"error: {PROG} {argv[0]} needs the training package (this install lacks {missing}): {TRAINING_INSTALL}",
              file=sys.stderr)  # fmt: skip
        raise SystemExit(2) from None
