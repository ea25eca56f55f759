"""What a checkpoint of this package records: its format, its task class, its data spec."""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any, Final

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.spec import DataSpec

CHECKPOINT_FORMAT: Final = 3
"""The checkpoint format this version writes and reads. 3: the output is the standardised residual of H poses to
a baseline (``residual_to``, normaliser buffer ``residual_std`` (H, 7)); 2 predicted one pose as a delta to the
current pose with a mean (``delta_mean``, ``delta_std``); 2 and 3 keep the data shapes in one ``spec``
hyperparameter (a :class:`~dlfd_lightning.core.spec.DataSpec` as a dict), 1 had them as separate hyperparameters."""


FORMAT_KEY: Final = "dlfd_format"
"""Where a checkpoint records its format."""


TASK_CLASS_KEY: Final = "dlfd_task_class"
"""Where a checkpoint records the import path of the task class that wrote it (what loads it back)."""


ZOO_PREFIX: Final = "zoo:"
"""What names a model zoo entry wherever a checkpoint path is taken (``zoo:NAME``)."""


ENCODER_HPARAMS: Final = ("backbone", "backbone_kwargs", "shared_encoder")
"""The task hyperparameters that, with the weights and the spec's ``in_chans``, decide what an encoder computes
(the flat names of earlier releases, which the encoder's identity hashes: it stays the same)."""

ENCODER_GROUP: Final = {"backbone": "backbone", "backbone_kwargs": "kwargs", "shared_encoder": "shared"}
"""Where :data:`ENCODER_HPARAMS` are in a task's ``encoder`` settings group (``tasks.settings.EncoderSettings``)."""


def encoder_hparams(hparams: Mapping[str, Any]) -> dict[str, Any]:
    """The :data:`ENCODER_HPARAMS` of a task's hyperparameters, flat (earlier releases) or in the ``encoder`` group."""
    group = hparams.get("encoder")
    if hasattr(group, "__dataclass_fields__"):
        group = {name: getattr(group, name) for name in ENCODER_GROUP.values()}
    if isinstance(group, Mapping):
        return {flat: group[field] for flat, field in ENCODER_GROUP.items() if field in group}
    return {k: hparams[k] for k in ENCODER_HPARAMS if k in hparams}


ENCODER_PREFIX: Final = "encoder."


FUSION_PREFIX: Final = "fusion."


NORMALIZER_PREFIX: Final = "normalizer."


def class_path_of(obj: object) -> str:
    """The import path of ``obj``'s class (``dlfd_lightning.tasks.regression.CNNRegressionTask``), as recorded."""
    return f"{type(obj).__module__}.{type(obj).__qualname__}"


def import_task_class(class_path: str, source: str) -> Any:
    """The class a checkpoint names by its import path.

    Raises:
        CheckpointError: If it cannot be imported (a task of another package or version).
    """
    module, _, name = class_path.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as err:
        raise CheckpointError(f"{source} names the task class {class_path!r}, which cannot be imported: {err}") from err


def check_format(checkpoint: Mapping[str, Any], source: str) -> None:
    """Refuse a checkpoint of another format than :data:`CHECKPOINT_FORMAT`, saying what to do.

    Raises:
        CheckpointError: For a missing, older or newer format.
    """
    version = checkpoint.get(FORMAT_KEY)
    if version == CHECKPOINT_FORMAT:
        return
    if version is None:
        raise CheckpointError(f"{source} was not written by a dlfd_lightning task (it has no {FORMAT_KEY!r})")
    if version == 1:
        raise CheckpointError(
            f"{source} is of checkpoint format 1 (dlfd_lightning 0.1), this version reads format {CHECKPOINT_FORMAT}; "
            "convert it with `python -m dlfd_lightning convert OLD.ckpt NEW.ckpt`, or train again"
        )
    if version == 2:
        raise CheckpointError(
            f"{source} is of checkpoint format 2 (dlfd_lightning 0.2), this version reads format {CHECKPOINT_FORMAT}: "
            "its model predicted a delta to the current pose, this version's a residual to a baseline over a "
            "horizon; convert it with `python -m dlfd_lightning convert OLD.ckpt NEW.ckpt` (it predicts the same "
            "poses), or train again"
        )
    raise CheckpointError(
        f"{source} is of checkpoint format {version!r}, this version reads format {CHECKPOINT_FORMAT}; "
        "load it with the dlfd_lightning version that wrote it"
    )


def checkpoint_spec(checkpoint: Mapping[str, Any], source: str) -> DataSpec:
    """The :class:`DataSpec` a checkpointed task was built for (its ``spec`` hyperparameter).

    Raises:
        CheckpointError: If the checkpoint has no spec or an invalid one.
    """
    values = checkpoint.get("hyper_parameters", {}).get("spec")
    if not isinstance(values, Mapping):
        raise CheckpointError(f"{source} holds no data spec (hyper_parameters['spec']); it is not a task checkpoint")
    try:
        return DataSpec.from_dict(values)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{source} holds an invalid data spec ({err})") from err
