"""Dependencies that one install has and the other lacks, imported where they are needed, with the install to run.

The training package (``pip install dlfd-lightning``) has them all. The deployment runtime
(``pip install ./runtime``, the distribution ``dlfd-lightning-runtime``) has numpy, OpenCV and onnxruntime only:
reading a recorded d-lfd trial needs scipy (its ``replay`` extra), and every training command needs torch.
"""

from __future__ import annotations

import importlib
import importlib.util
from types import ModuleType
from typing import Final

TRAINING_INSTALL: Final = "pip install dlfd-lightning"
"""What gives every module of the package (torch, Lightning and the rest)."""

REPLAY_INSTALL: Final = "pip install 'dlfd-lightning-runtime[replay]'"
"""What adds scipy to the runtime install: reading recorded d-lfd trials (their MATLAB files)."""

TRAINING_MODULES: Final = frozenset(
    {"torch", "torchvision", "lightning", "torchmetrics", "timm", "jsonargparse", "yaml", "matplotlib",
     "safetensors", "pyarrow", "av", "onnx", "onnxscript", "tensorboard", "scipy"}
)  # fmt: skip
"""Top-level modules the training package has and the runtime install lacks."""


class MissingDependency(ModuleNotFoundError):
    """A module this install lacks, with the one line that says what to install."""


def require(module: str, purpose: str, install: str = REPLAY_INSTALL) -> ModuleType:
    """``import module``, or a :class:`MissingDependency` naming ``purpose`` and the ``install`` that adds it."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as err:
        if err.name is None or err.name.split(".")[0] != module.split(".")[0]:
            raise  # something else is missing: not ours to explain
        raise MissingDependency(
            f"{purpose} needs {module.split('.')[0]}, which this install lacks: {install} (or the training "
            f"package: {TRAINING_INSTALL})",
            name=err.name,
        ) from None


def is_runtime_install() -> bool:
    """Whether this is the runtime install: the package without its training rooms."""
    return importlib.util.find_spec("dlfd_lightning.training") is None


def missing_training_module(err: ModuleNotFoundError) -> str | None:
    """The training-only module whose absence raised ``err``, or None for any other module.

    That is ``torch`` and the like, or a room of the package the runtime install leaves out
    (``dlfd_lightning.apps.cv``).
    """
    name = err.name or ""
    if name.split(".")[0] in TRAINING_MODULES:
        return name.split(".")[0]
    return name if name.startswith("dlfd_lightning.") and is_runtime_install() else None
