"""The tasks' shared settings: small frozen dataclasses, each field documented once, and the old flat names.

A config's ``model.init_args`` holds one mapping per group beside the task's own arguments (LightningCLI and
jsonargparse build the dataclasses; ``--print_config`` shows the groups):

.. code-block:: yaml

    model:
      class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
      init_args:
        encoder: {backbone: fcnn, kwargs: {widths: [16, 32, 64]}}
        fusion: {image_features: 30, state_features: 25, calibration_features: 25}
        augment: {shift: 2}
        head_hidden: [20]

and one field is set from the command line as ``--model.init_args.augment.shift 2``. KF-RMLP's filter is the
group ``filter`` (:class:`~dlfd_lightning.optim.settings.EKFSettings`).

In earlier releases these were flat keyword arguments (``backbone``, ``backbone_kwargs``, ``augment_shift``,
``p0``, ...); 1.0 removed them. :data:`FLAT_KEYS` maps every flat name to its group and field:
:func:`group_hparams` uses it to refuse a flat key in a config, a command line or a task's arguments, naming its
grouped key, and to read checkpoints of earlier releases in groups. The zoo's files keep their flat
hyperparameters (their bytes are checked) and load through the same table.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Final, TypeVar

from dlfd_lightning.core.settings import flatten, group_flat
from dlfd_lightning.optim.settings import EKFSettings


@dataclass(frozen=True)
class EncoderSettings:
    """The per-frame image encoder of a task that reads frames.

    Attributes:
        backbone: Encoder name (``fcnn``, ``lenet``, ``alexnet``, ``vgg19``, ``resnet18``, ``googlenet`` or any
            timm model name), built without downloaded weights; None (a RecurrentTask's default): no encoder,
            the task reads the cached features the data serves.
        kwargs: Constructor arguments of the backbone (e.g. F-CNN ``widths``).
        weights: Optional local weights file for the backbone.
        shared: One encoder for all views (the default) or one per view.
    """

    backbone: str | None = "fcnn"
    kwargs: dict[str, Any] | None = None
    weights: str | None = None
    shared: bool = True


@dataclass(frozen=True)
class FusionSettings:
    """The AUG fusion of the image features with the robot state and the calibration, per step.

    Attributes:
        image_features: Width of the projected image features per step.
        state_features: Width of the robot-state branch.
        calibration_features: Width of the calibration branch (0 drops it).
    """

    image_features: int = 30
    state_features: int = 25
    calibration_features: int = 25


@dataclass(frozen=True)
class AugmentSettings:
    """Training-time augmentation (0: none of that kind); validation, test and predict see the data as it is.

    Attributes:
        shift: Random shift of the frames, up to this many pixels (needs frames: an encoder).
        jitter: Brightness and contrast jitter, factors in ``[1 - j, 1 + j]`` (needs frames: an encoder).
        command_offset: Std (mm) of one random position offset added to every command of a window and to its
            labels, a steady servo error (see :class:`~dlfd_lightning.tasks.augmentation.CommandOffset`).
    """

    shift: int = 0
    jitter: float = 0.0
    command_offset: float = 0.0


KF_FILTER: Final = EKFSettings(p0=1.0, r=1.0, r_min=0.1, q=1e-3, q_min=1e-6, anneal_steps=3000, mode="global")
"""KF-RMLP's default filter: suited to targets of unit variance (the standardised residual), chosen on tiny
synthetic runs; the literature's ``p0 = 100`` learnt as fast there but generalised worse and left bands at the
prior's width. ``r`` and ``r_min`` are in standardised target units."""

GROUPS: Final[dict[str, type[Any]]] = {
    "encoder": EncoderSettings,
    "fusion": FusionSettings,
    "augment": AugmentSettings,
    "filter": EKFSettings,
}
"""Every settings group a task may take: its argument name and dataclass."""

FLAT_KEYS: Final[dict[str, tuple[str, str]]] = {
    "backbone": ("encoder", "backbone"),
    "backbone_kwargs": ("encoder", "kwargs"),
    "backbone_weights": ("encoder", "weights"),
    "shared_encoder": ("encoder", "shared"),
    **{f.name: ("fusion", f.name) for f in dataclasses.fields(FusionSettings)},
    **{f"augment_{f.name}": ("augment", f.name) for f in dataclasses.fields(AugmentSettings)},
    **{name: ("filter", name) for name in EKFSettings.names()},
}
"""Every flat task argument of earlier releases (``backbone``, ``augment_shift``, ``p0``, ...): its (group, field)."""

S = TypeVar("S")


def coerce(value: Any, default: S, name: str) -> S:
    """``value`` as settings of ``default``'s class: itself, or a mapping of fields over ``default``'s values.

    A reloaded checkpoint and an ensemble's member give dicts; the fields a mapping leaves out keep the task's
    defaults (``default``, the argument's default in the task's signature).

    Raises:
        ValueError: For another type or an unknown field, naming the group's fields.
    """
    cls = type(default)
    if isinstance(value, cls):
        return value
    if hasattr(value, "as_dict"):  # a jsonargparse Namespace
        value = value.as_dict()
    if isinstance(value, Mapping):
        try:
            return dataclasses.replace(default, **value)  # type: ignore[type-var]
        except TypeError as err:
            known = [f.name for f in dataclasses.fields(cls)]  # type: ignore[arg-type]
            raise ValueError(f"{name}: {err}; its settings are {known}") from err
    raise ValueError(f"{name} must be a {cls.__name__} or a mapping of its settings, got {value!r}")


def group_hparams(
    hparams: Mapping[str, Any],
    groups: Mapping[str, type[Any]],
    where: str = "the task's arguments",
    strict: bool = True,
) -> dict[str, Any]:
    """Task arguments in the grouped form: a flat key of :data:`FLAT_KEYS` refused (strict) or moved in.

    Other keys are kept as they are (see :func:`~dlfd_lightning.core.settings.group_flat`: strict for what a
    user wrote, not for a checkpoint or zoo entry of an earlier release).

    Raises:
        ValueError: For a flat key (strict), or one setting given both flat and grouped with different values.
    """
    own = {flat: where for flat, where in FLAT_KEYS.items() if where[0] in groups}
    return group_flat(hparams, own, where, "dlfd_lightning.tasks.settings", ValueError, strict)


def flat_hparams(hparams: Mapping[str, Any]) -> dict[str, Any]:
    """Task arguments as flat keys (``fusion.image_features``: ``image_features``), flat or grouped ones alike."""
    return flatten(hparams, FLAT_KEYS)
