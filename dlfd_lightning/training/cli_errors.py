"""Lightning's parser with the package's short errors (:mod:`dlfd_lightning.core.cli_errors`)."""

from __future__ import annotations

import sys
from typing import NoReturn

from jsonargparse import ArgumentParser
from lightning.pytorch.cli import LightningArgumentParser

from dlfd_lightning.core.cli_errors import short_error


class ShortErrorParser(LightningArgumentParser):
    """Lightning's parser, with errors of at most three lines (see the module)."""

    def error(self, message: str, ex: Exception | None = None) -> NoReturn:
        """Print :func:`short_error` and exit with 2; as jsonargparse does where it raises instead of exiting."""
        if not self.exit_on_error:
            ArgumentParser.error(self, message, ex)
        parser = getattr(ex, "subcommand_parser", None) or self
        print(short_error(parser, message), file=sys.stderr)
        sys.exit(2)
