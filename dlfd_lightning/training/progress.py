"""Lightning's progress bar on stderr, so that stdout carries a command's results alone."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Mapping
from typing import Any

from lightning.pytorch.callbacks import ProgressBar, TQDMProgressBar
from lightning.pytorch.callbacks.progress.tqdm_progress import Tqdm


def _on_stderr(make: Callable[[], Tqdm]) -> Tqdm:
    # Lightning's bars are made with file=sys.stdout, read when each is made
    with contextlib.redirect_stdout(sys.stderr):
        return make()


class StderrProgressBar(TQDMProgressBar):
    """:class:`~lightning.pytorch.callbacks.TQDMProgressBar`, every bar drawn on stderr."""

    def init_sanity_tqdm(self) -> Tqdm:
        """The sanity check's bar, on stderr."""
        return _on_stderr(super().init_sanity_tqdm)

    def init_train_tqdm(self) -> Tqdm:
        """The training bar, on stderr."""
        return _on_stderr(super().init_train_tqdm)

    def init_predict_tqdm(self) -> Tqdm:
        """The prediction bar, on stderr."""
        return _on_stderr(super().init_predict_tqdm)

    def init_validation_tqdm(self) -> Tqdm:
        """The validation bar, on stderr."""
        return _on_stderr(super().init_validation_tqdm)

    def init_test_tqdm(self) -> Tqdm:
        """The test bar, on stderr."""
        return _on_stderr(super().init_test_tqdm)


def wants_stderr_progress_bar(settings: Mapping[str, Any], callbacks: list[Any]) -> bool:
    """Whether a trainer of ``settings`` and ``callbacks`` would draw Lightning's own bar (on stdout) instead."""
    return settings.get("enable_progress_bar", True) is not False and not any(
        isinstance(c, ProgressBar) for c in callbacks
    )
