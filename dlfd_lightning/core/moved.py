"""Module names of 0.x that 1.0 removed: importing one is an error that names the module holding its names now.

``import dlfd_lightning.zoo`` (0.7) or ``from dlfd_lightning.apps.cv_report import write_report`` (0.13) raises a
:class:`ModuleNotFoundError` saying where to import from instead; a config's ``class_path`` under an old name
fails the same way. The finder sits last on ``sys.meta_path``, so it only answers names no file holds.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys
from typing import Any, Final

MOVED: Final[dict[str, str]] = {
    # 0.7 -> 0.8: the flat modules went into layers (and were kept as aliases until 1.0)
    "constants": "core.constants",
    "errors": "core.errors",
    "files": "core.files",
    "spec": "core.spec",
    "distributed": "core.distributed",
    "metrics": "evaluation.metrics",
    "baselines": "evaluation.baselines",
    "bands": "evaluation.bands",
    "plots": "evaluation.plots",
    "sampling": "data.sampling",
    "bagging": "data.bagging",
    "checkpoints": "io.checkpoints (or io.format, io.weights, io.encoders, io.convert)",
    "zoo": "io.zoo (or io.zoo_registry, io.pretrained; load_pretrained is dlfd_lightning.load_pretrained too)",
    "callbacks": "training.callbacks",
    "ensemble_training": "training.ensemble_training",
    "benchmark": "apps.benchmark.run",
    "transfer": "apps.transfer.run",
    "policy": "apps.deploy.policy",
    # 0.13 -> 1.0: apps/ and data/ in subpackages by job
    "apps.cv_collect": "apps.cv.collect",
    "apps.cv_compare": "apps.cv.compare",
    "apps.cv_config": "apps.cv.config",
    "apps.cv_drift": "apps.cv.drift",
    "apps.cv_report": "apps.cv.report",
    "apps.benchmark_config": "apps.benchmark.config",
    "apps.benchmark_report": "apps.benchmark.report",
    "apps.transfer_table": "apps.transfer.table",
    "apps.retarget": "apps.transfer.retarget",
    "apps.policy": "apps.deploy.policy",
    "apps.onnx_policy": "apps.deploy.onnx_policy",
    "apps.onnx_export": "apps.deploy.onnx_export",
    "apps.stream": "apps.deploy.stream",
    "apps.lerobot_export": "apps.lerobot.export",
    "data.layout": "data.dlfd.layout",
    "data.reader": "data.dlfd.reader",
    "data.sync": "data.dlfd.sync",
    "data.lerobot_layout": "data.lerobot.layout",
    "data.lerobot_reader": "data.lerobot.reader",
    "data.lerobot_writer": "data.lerobot.writer",
    "data.lerobot_stats": "data.lerobot.stats",
    "data.synthetic_motion": "data.synthetic.motion",
    "data._rig": "data.synthetic._rig",
    "data._scene": "data.synthetic._scene",
}
"""Removed module (under ``dlfd_lightning.``) -> where its names are now (under ``dlfd_lightning.``).

``apps.cv``, ``apps.benchmark``, ``apps.transfer`` and ``data.synthetic`` were modules and are packages now, so
their old names import (the package) and only the names they held fail, as Python's ``ImportError``: the
CHANGELOG lists where each went.
"""

PACKAGE: Final = "dlfd_lightning"


def moved_message(old: str) -> str | None:
    """The error's text for the removed module ``dlfd_lightning.<old>``, or None if ``old`` is no such name."""
    if old not in MOVED:
        return None
    return f"{PACKAGE}.{old} was removed in 1.0: import from {PACKAGE}.{MOVED[old]}"


class RemovedModuleFinder(importlib.abc.MetaPathFinder):
    """Answers an import of a name of :data:`MOVED` with a :class:`ModuleNotFoundError` naming its new place."""

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> importlib.machinery.ModuleSpec | None:
        """None for every name but a removed one (for which it raises)."""
        package, dot, rest = fullname.partition(".")
        if package == PACKAGE and dot and rest in MOVED:
            raise ModuleNotFoundError(str(moved_message(rest)), name=fullname)
        return None


def install() -> None:
    """Put the finder on ``sys.meta_path`` once, last."""
    if not any(isinstance(f, RemovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.append(RemovedModuleFinder())
