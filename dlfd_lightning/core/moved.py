"""The modules of 0.7 that moved into layers in 0.8, importable from their old names for one version.

``import dlfd_lightning.zoo`` (or ``from dlfd_lightning.checkpoints import read_checkpoint``, or a config's
``class_path: dlfd_lightning.callbacks.PredictionWriter``) still works and warns once with a
:class:`DeprecationWarning` naming the new place. An old module whose names now live in several modules
(``zoo``: the store, the registry and the loader) looks each name up in them in turn.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import types
import warnings
from collections.abc import Sequence
from typing import Any, Final

MOVED: Final[dict[str, tuple[str, ...]]] = {
    "constants": ("core.constants",),
    "errors": ("core.errors",),
    "files": ("core.files",),
    "spec": ("core.spec",),
    "distributed": ("core.distributed",),
    "metrics": ("evaluation.metrics",),
    "baselines": ("evaluation.baselines",),
    "bands": ("evaluation.bands",),
    "plots": ("evaluation.plots",),
    "sampling": ("data.sampling",),
    "bagging": ("data.bagging",),
    "checkpoints": (
        "io.checkpoints",
        "io.format",
        "io.weights",
        "io.encoders",
        "io.convert",
    ),
    "zoo": ("io.zoo", "io.zoo_registry", "io.pretrained"),
    "callbacks": ("training.callbacks",),
    "ensemble_training": ("training.ensemble_training",),
    "benchmark": ("apps.benchmark",),
    "transfer": ("apps.transfer",),
    "policy": ("apps.policy",),
}
"""Old module (under ``dlfd_lightning.``) -> the modules that now hold its names, in lookup order."""

_PACKAGE: Final = "dlfd_lightning"


class MovedModule(types.ModuleType):
    """A stand-in for a moved module: every attribute read comes from the modules that now hold it."""

    def __init__(self, name: str, targets: Sequence[str]) -> None:
        super().__init__(name, f"Moved to {', '.join(targets)} (0.8).")
        self._targets = tuple(targets)

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__"):
            raise AttributeError(attr)
        for target in self._targets:
            module = importlib.import_module(target)
            if hasattr(module, attr):
                return getattr(module, attr)
        raise AttributeError(f"module {self.__name__!r} (moved to {', '.join(self._targets)}) has no {attr!r}")

    def __dir__(self) -> list[str]:
        return sorted({n for t in self._targets for n in dir(importlib.import_module(t)) if not n.startswith("_")})


class MovedModuleFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds the old names of :data:`MOVED` (after every real module: it only answers what no file holds)."""

    def find_spec(self, fullname: str, path: Any = None, target: Any = None) -> importlib.machinery.ModuleSpec | None:
        """A spec for an old module name, else None."""
        package, _, leaf = fullname.rpartition(".")
        if package != _PACKAGE or leaf not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(fullname, self)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        """The stand-in module, with the warning that names the new place."""
        targets = [f"{_PACKAGE}.{t}" for t in MOVED[spec.name.rpartition(".")[2]]]
        warnings.warn(
            f"{spec.name} moved to {targets[0]} in dlfd_lightning 0.8"
            + (f" (and {', '.join(targets[1:])})" if len(targets) > 1 else "")
            + "; the old name goes in 0.9",
            DeprecationWarning,
            stacklevel=2,
        )
        return MovedModule(spec.name, targets)

    def exec_module(self, module: types.ModuleType) -> None:
        """Nothing to run: the stand-in reads from the new modules."""


def install() -> None:
    """Put the finder on ``sys.meta_path`` once, last."""
    if not any(isinstance(f, MovedModuleFinder) for f in sys.meta_path):
        sys.meta_path.append(MovedModuleFinder())
