"""Third-party notices a user of the package cannot act on, silenced at their source.

Each is filtered by the logger or module that emits it and by its message, never globally: a new warning from
the same libraries still shows. What is silenced, and why:

* Lightning's "💡 Tip:" lines (litlogger, litmodels): advertisements for cloud services, once a fit each;
* torch's deprecation of ``isinstance(treespec, LeafSpec)``, which Lightning's own ``_pytree`` module triggers
  (three times a fit), and jsonargparse's deprecations of the calls Lightning's CLI makes (``skip_none``,
  ``add_instantiator``, ``instantiate_classes``): Lightning's to change, not the user's.
"""

from __future__ import annotations

import logging
import warnings

TIP_PREFIX = "💡 Tip:"
"""How Lightning's advertisements begin."""
TIP_LOGGERS = ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero")
"""The loggers Lightning's ``rank_zero_info`` writes through."""
JSONARGPARSE_DEPRECATIONS = (
    r"\s*By default only one JsonargparseDeprecationWarning",
    r"\s*\S+ (parameter )?was deprecated in v4\.",
    r"\s*``\S+`` was deprecated in v4\.",
)
"""How jsonargparse's deprecation messages begin (its warnings start with a newline and an indent)."""


class _DropTips(logging.Filter):
    """Drop a record whose message is one of Lightning's tips."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.getMessage()).startswith(TIP_PREFIX)


def silence_third_party_notices() -> None:
    """Install the filters (idempotent: a second call adds nothing)."""
    for name in TIP_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, _DropTips) for f in logger.filters):
            logger.addFilter(_DropTips())
    warnings.filterwarnings(
        "ignore",
        message=r"`isinstance\(treespec, LeafSpec\)` is deprecated",
        module=r"lightning\.pytorch\.utilities\._pytree",
    )
    for message in JSONARGPARSE_DEPRECATIONS:  # the package's own deprecations pass through the same module
        warnings.filterwarnings(
            "ignore", message=message, category=DeprecationWarning, module=r"lightning\.pytorch\.cli"
        )
