"""Checkpoint compatibility of a task: what it stamps on a checkpoint, what it refuses, where fine-tuning starts.

A task meets other data (a DataModule, a checkpoint, a zoo entry) only through these functions, so every
refusal names the fields that differ and what to do, in one wording.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, MutableMapping, Sequence
from pathlib import Path
from types import FrameType
from typing import Any, ClassVar, cast

from lightning.pytorch.utilities import rank_zero_info
from torch import nn

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.settings import as_plain
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.io.checkpoints import read_checkpoint
from dlfd_lightning.io.format import (
    CHECKPOINT_FORMAT,
    FORMAT_KEY,
    TASK_CLASS_KEY,
    check_format,
    checkpoint_spec,
    class_path_of,
)
from dlfd_lightning.tasks.online_settings import fill_missing
from dlfd_lightning.tasks.settings import group_hparams


def refuse_mismatch(model: DataSpec, data: DataSpec, what: str) -> None:
    """Raise naming each field in which ``data`` (of ``what``) differs from the ``model``'s spec.

    Raises:
        CheckpointError: If any field differs.
    """
    diff = model.differences(data)
    if not diff:
        return
    fields = [name for name, _, _ in diff]
    hint = (
        "serve what the model was trained on: frames (no data.encoder_ckpt) for feature_dim 0, else the "
        "features of its encoder (data.encoder_ckpt = that encoder's checkpoint)"
        if {"encoder_hash", "feature_dim"} & set(fields)
        else "configure the data as the model was trained"
    )
    listed = "; ".join(f"{name}: model {mine}, {what} {theirs}" for name, mine, theirs in diff)
    raise CheckpointError(f"the model was built for other data ({listed}); {hint}")


def load_initial_weights(task: nn.Module, spec: DataSpec, source: str) -> None:
    """Load every weight and the normalisation statistics of a zoo entry (``zoo:NAME``) or task checkpoint.

    Fine-tuning starts there: the entry must be a model of ``task``'s class, built for the same data spec
    (views in the same order, window, image size, state fields, horizon).

    Raises:
        CheckpointError: For an unknown, missing or altered source, another task class, another spec, or
            weights of other shapes.
    """
    checkpoint = read_checkpoint(source, "init_from")  # a zoo entry too
    state, task_class = checkpoint["state_dict"], checkpoint.get(TASK_CLASS_KEY)
    theirs = checkpoint_spec(checkpoint, f"init_from {source}")
    mine = class_path_of(task)
    if task_class is not None and task_class != mine:
        raise CheckpointError(f"init_from {source} is a {task_class}; this model is a {mine}")
    refuse_mismatch(spec, theirs, f"init_from {source}")
    fill_missing(state, task)  # an entry of an earlier release: the rule none
    try:
        task.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise CheckpointError(f"init_from {source}: its weights do not fit this model ({err})") from err


def stamp(checkpoint: dict[str, Any], task: object) -> None:
    """Record the checkpoint format (later versions refuse or convert old files) and the task's class."""
    checkpoint[FORMAT_KEY] = CHECKPOINT_FORMAT
    checkpoint[TASK_CLASS_KEY] = class_path_of(task)


def check_loaded(checkpoint: dict[str, Any], spec: DataSpec, bands: nn.Module | None) -> None:
    """Refuse a checkpoint of another format, or one built for other data than ``spec``.

    A banded task's checkpoint written before its band was calibrated has no ``bands.*`` entries: they are
    filled with the uncalibrated band, so it loads.

    Raises:
        CheckpointError: For another format or another spec.
    """
    check_format(checkpoint, "the checkpoint")
    # the model may have been built from the current data's spec: the checkpoint's own record decides
    refuse_mismatch(checkpoint_spec(checkpoint, "the checkpoint"), spec, "data")
    if bands is not None:
        state = checkpoint.setdefault("state_dict", {})
        for name, value in bands.state_dict(prefix="bands.").items():
            state.setdefault(name, value.clone())


class CheckpointCompat:
    """The checkpoint hooks of :class:`~dlfd_lightning.tasks.base.PoseTask`, mixed into it.

    Plain-data hyperparameters, the format stamp, and every refusal of a checkpoint, initial weights or data
    built for another spec.
    """

    spec: DataSpec
    bands: nn.Module | None
    _initialised: bool
    SETTINGS: ClassVar[Mapping[str, type[Any]]] = {}
    """The task's settings groups (:mod:`~dlfd_lightning.tasks.settings`): argument name and dataclass."""

    @classmethod
    def group_hparams(cls, hparams: Mapping[str, Any], where: str = "", strict: bool = True) -> dict[str, Any]:
        """This task's arguments with the flat settings of earlier releases in their groups (see ``group_hparams``)."""
        return group_hparams(hparams, cls.SETTINGS, where or f"{cls.__name__}'s arguments", strict)

    @classmethod
    def from_hparams(cls, hparams: Mapping[str, Any], where: str = "", strict: bool = True) -> Any:
        """The task built from saved hyperparameters, flat (earlier releases, the zoo's files) or grouped."""
        return cls(**cls.group_hparams(hparams, where, strict))

    def save_hyperparameters(
        self,
        *args: Any,
        ignore: Sequence[str] | str | None = None,
        frame: FrameType | None = None,
        logger: bool = True,
    ) -> None:
        """Lightning's ``save_hyperparameters``, with the spec stored as the plain dict of :attr:`spec`.

        Plain data, so ``torch.load(checkpoint, weights_only=True)`` needs no class of this package.
        """
        current = inspect.currentframe()
        super().save_hyperparameters(  # type: ignore[misc]
            *args, ignore=ignore, frame=frame or (current.f_back if current else None), logger=logger
        )
        stores = (self._hparams, self._hparams_initial)  # type: ignore[attr-defined]
        for hparams in cast(tuple[MutableMapping[str, Any], ...], stores):
            if "spec" in hparams:
                hparams["spec"] = self.spec.to_dict()
            for name in self.SETTINGS:
                if name in hparams:
                    hparams[name] = as_plain(hparams[name])  # the groups as dicts

    @classmethod
    def load_from_checkpoint(cls, checkpoint_path: Any, *args: Any, **kwargs: Any) -> Any:
        """Lightning's ``load_from_checkpoint``, once :func:`~dlfd_lightning.io.checkpoints.read_checkpoint` passed.

        The flat settings of an earlier release's checkpoint are read in their groups (Lightning would drop
        them: they are no arguments any more); ``kwargs`` replace saved arguments (grouped: a flat one is an
        error naming its grouped key), and a group's mapping replaces the fields it names.
        """
        if isinstance(checkpoint_path, (str, Path)):
            checkpoint = read_checkpoint(checkpoint_path)  # a missing, damaged or old file: one clear CheckpointError
            saved = dict(checkpoint.get("hyper_parameters") or {})
            where = f"the hyper_parameters of {checkpoint_path}"
            merged = cls.group_hparams(saved, where, strict=False)  # an earlier release wrote them flat
            for key, value in cls.group_hparams(kwargs, "load_from_checkpoint's arguments").items():
                if key in cls.SETTINGS and isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
                    value = {**merged[key], **value}  # a group's mapping replaces the fields it names
                merged[key] = value
            kwargs = {k: v for k, v in merged.items() if k not in saved or saved[k] is not v}
        return super().load_from_checkpoint(checkpoint_path, *args, **kwargs)  # type: ignore[misc]

    def load_initial_weights(self, source: str) -> None:
        """Take every weight and the statistics of ``source`` (:func:`.load_initial_weights`)."""
        load_initial_weights(cast(nn.Module, self), self.spec, source)
        self._initialised = True
        rank_zero_info(f"initial weights and normalisation statistics from {source}")

    def check_data_compatible(self, datamodule: Any) -> None:
        """Refuse a DataModule whose spec differs from the model's, naming every field that differs."""
        spec = getattr(datamodule, "spec", None)
        if isinstance(spec, DataSpec):
            refuse_mismatch(self.spec, spec, "data")

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Stamp the checkpoint format and the task's class."""
        stamp(checkpoint, self)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse checkpoints of another format or data; an uncalibrated band's loads uncalibrated.

        One written before the online rule existed loads with the rule ``none``.
        """
        check_loaded(checkpoint, self.spec, self.bands)
        fill_missing(checkpoint.setdefault("state_dict", {}), cast(nn.Module, self))
