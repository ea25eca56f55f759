"""Results on stdout, everything else on stderr: the one channel a command's tables are reported through.

A table or figure the user ran the command for (a stage's metrics, the shipped predictor's row, an ensemble's
size table) goes to :func:`report_result`, which logs it on the ``dlfd_lightning.results`` logger on the
process of global rank 0. The command line (:mod:`dlfd_lightning.main`) prints that logger on stdout and the
package's other logs, Lightning's and the progress bars on stderr, so ``> results.txt`` keeps the tables
alone; in a script or a test the records reach the root logger as any other.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Final, TypeVar

_F = TypeVar("_F", bound=Callable[..., None])

try:  # Lightning keeps the process's global rank on this decorator (it sets rank_zero_only.rank under DDP)
    from lightning_utilities.core.rank_zero import rank_zero_only
except ModuleNotFoundError:  # the runtime install (no Lightning) runs one process: it reports everything

    def rank_zero_only(fn: _F) -> _F:  # type: ignore[no-redef]
        """Runs ``fn`` as it is: without Lightning there is no other rank."""
        return fn


RESULTS_LOGGER: Final = "dlfd_lightning.results"
"""The logger of the results: printed on stdout by the command line."""

_log = logging.getLogger(RESULTS_LOGGER)


@rank_zero_only
def report_result(text: str) -> None:
    """Report a table or figure the command was run for (global rank 0 only)."""
    _log.info(text)
