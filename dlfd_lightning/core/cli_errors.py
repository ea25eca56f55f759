"""Command-line errors as people expect them: the error, a did-you-mean, and where the options are.

A parser's usage (about 95 lines for ``fit``) printed before the one line that matters hides it: these print
that line, the closest known option for a mistyped one, and the ``--help`` to run, in at most three lines on
stderr. :class:`CommandParser` is the package's own subcommands' parser (argparse, no torch);
:class:`~dlfd_lightning.training.cli_errors.ShortErrorParser` is Lightning's for ``fit`` .. ``predict``.
"""

from __future__ import annotations

import argparse
import difflib
import re
import sys
from collections.abc import Iterable
from typing import Any, NoReturn

UNRECOGNIZED = re.compile(r"unrecognized arguments:\s*(.*)", re.S | re.I)
"""jsonargparse's message for flags no parser knows."""
INVALID_CHOICE = re.compile(r"invalid choice: '([^']*)' \(choose from (.*)\)")
"""argparse's message for a subcommand or choice it does not know."""
CAUSE = re.compile(r"not accepted|not expected|does not exist|unrecognized|invalid|not a valid|must be", re.I)
"""The line of a nested jsonargparse message that says what is wrong (a Union's errors list every subtype's)."""
MAX_MESSAGE_LINES = 2
"""How much of a (nested) jsonargparse message is shown: its first lines hold the cause."""


def option_strings(parser: Any) -> list[str]:
    """Every ``--option`` a parser and its subcommands' parsers take."""
    found: list[str] = []
    for action in getattr(parser, "_actions", []):
        found += [s for s in action.option_strings if s.startswith("--")]
        for sub in (getattr(action, "_name_parser_map", None) or {}).values():  # a subcommands action
            found += option_strings(sub)
    return found


def did_you_mean(unknown: Iterable[str], known: Iterable[str]) -> list[tuple[str, str]]:
    """Each unknown ``--flag`` with its closest known option, where one is close (values are skipped)."""
    known = list(dict.fromkeys(known))
    hints = []
    for word in unknown:
        flag = word.split("=", 1)[0]
        if not flag.startswith("--"):
            continue
        close = difflib.get_close_matches(flag, known, n=1, cutoff=0.75)
        if close:
            hints.append((flag, close[0]))
    return hints


def short_error(parser: Any, message: str) -> str:
    """The lines to print for ``message`` from ``parser``: the error, a did-you-mean, the help to run."""
    lines = [line.strip() for line in message.strip().splitlines() if line.strip()]
    text = " ".join(lines[:MAX_MESSAGE_LINES])
    causes = [line for line in lines[1:] if CAUSE.search(line) and "NoneType" not in line]
    if len(lines) > MAX_MESSAGE_LINES and causes:  # a nested message: its key, then the innermost cause
        text = f"{lines[0].rstrip(':')}: {causes[-1]}"
    out = [f"error: {text}"]
    choice = INVALID_CHOICE.search(message)
    if choice:
        allowed = [c.strip().strip("'") for c in choice.group(2).split(",")]
        close = difflib.get_close_matches(choice.group(1), allowed, n=1, cutoff=0.6)
        if close:
            out.append(f"did you mean {close[0]}?")
    match = UNRECOGNIZED.search(message)
    if match:
        hints = did_you_mean(match.group(1).split(), option_strings(parser))
        if len(hints) == 1:
            out.append(f"did you mean {hints[0][1]}?")
        elif hints:
            out.append("did you mean " + ", ".join(f"{right} for {wrong}" for wrong, right in hints) + "?")
    prog = str(getattr(parser, "prog", "python -m dlfd_lightning")).replace(" [options]", "")
    out.append(f"run `{prog} --help` for the options")
    return "\n".join(out)


class CommandParser(argparse.ArgumentParser):
    """argparse's parser with errors of at most three lines (see the module); its subparsers are the same."""

    def error(self, message: str) -> NoReturn:
        """Print :func:`short_error` and exit with 2."""
        print(short_error(self, message), file=sys.stderr)
        sys.exit(2)
