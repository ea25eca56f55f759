"""A trained model on new camera views: the map onto its own views, the retargeted copy, what a fine-tune trains."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any, Final

from torch import nn

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.io.format import class_path_of, import_task_class

FINETUNE_MODES: Final = ("adapt", "encoder", "all")
"""What a fine-tune trains: ``adapt`` the normalisation layers (BatchNorm, their running statistics too) and the
first layer that reads the images; ``encoder`` the whole image encoder; ``all`` every weight."""

_NORM_LAYERS: Final = (nn.modules.batchnorm._BatchNorm, nn.LayerNorm, nn.GroupNorm)


def map_views(
    model_views: Sequence[str], data_views: Sequence[str], view_map: Mapping[str, str] | None
) -> dict[str, str]:
    """``{data view: model view}``: which of the model's views each served view stands in for.

    Without ``view_map`` the data must serve the model's own views in its order. With it, every data view
    needs an entry, the entries must name distinct views of the model, and the data's order must be the
    model's once mapped (a model's views are not interchangeable: each has its own place in its input).

    Raises:
        CheckpointError: Naming what does not match, and the order or map that would.
    """
    model, data = list(model_views), list(data_views)
    if view_map is None:
        if data != model:
            example = ", ".join(f"{d}: {m}" for d, m in zip(data, model, strict=False))
            raise CheckpointError(
                f"the model reads the views {model} (in this order); the data serves {data}. Feeding it other "
                f"views takes an explicit map from each served view to the model's view it stands in for, e.g. "
                f"--view_map '{{{example}}}'"
            )
        return {v: v for v in model}
    mapping = {str(k): str(v) for k, v in view_map.items()}
    problems = []
    if sorted(mapping) != sorted(data):
        problems.append(f"its keys {sorted(mapping)} must be the served views {data}")
    unknown = sorted(set(mapping.values()) - set(model))
    if unknown:
        problems.append(f"{unknown} are not views of the model ({model})")
    elif len(set(mapping.values())) != len(mapping):
        problems.append("two served views map onto one view of the model")
    if not problems and [mapping[v] for v in data] != model:
        order = sorted(data, key=lambda v: model.index(mapping[v]))
        mapped = [mapping[v] for v in data]
        problems.append(f"mapped, the served order {mapped} is not the model's {model}: serve {order}")
    if problems:
        raise CheckpointError(f"--view_map {mapping}: " + "; ".join(problems))
    return mapping


def retarget(task: Any, views: Sequence[str]) -> Any:
    """A copy of ``task`` (same class, hyperparameters and weights) whose spec names ``views`` instead of its own.

    The copy is a model of the new views: its checkpoints, the data checks and the policy hold it to them.
    Hyperparameters that are not saved (the optimiser) take their defaults; set them on the copy.

    Raises:
        CheckpointError: If ``views`` are not as many as the task's.
    """
    copy = fresh(task, views)
    copy.load_state_dict(task.state_dict(), strict=True)
    return copy


def fresh(source: Any, views: Sequence[str]) -> Any:
    """The source's architecture for ``views``, from its own initialisation (statistics from its training data).

    Raises:
        CheckpointError: If ``views`` are not as many as the source's.
    """
    spec: DataSpec = source.spec
    if len(views) != spec.num_views:
        raise CheckpointError(f"the model reads {spec.num_views} views {list(spec.views)}; got {list(views)}")
    hparams = {k: v for k, v in dict(source.hparams).items() if not k.startswith("_") and k != "init_from"}
    hparams["spec"] = dataclasses.replace(spec, views=tuple(views)).to_dict()
    return import_task_class(class_path_of(source), "the model to transfer").from_hparams(hparams)


def first_image_layers(task: nn.Module) -> list[nn.Module]:
    """The layers that read the images first.

    Each encoder backbone's first convolution; for a task on cached features, the fusion's first linear layer
    over them.
    """
    encoder = getattr(task, "encoder", None)
    if encoder is not None and hasattr(encoder, "backbones"):
        firsts = [next((m for m in b.modules() if isinstance(m, nn.Conv2d)), None) for b in encoder.backbones]
        return [m for m in firsts if m is not None]
    fusion = getattr(task, "fusion", None)
    image = getattr(fusion, "image", None)
    first = next((m for m in image.modules() if isinstance(m, nn.Linear)), None) if image is not None else None
    return [first] if first is not None else []


def set_trainable(task: nn.Module, mode: str) -> int:
    """Let only the parts ``mode`` names (:data:`FINETUNE_MODES`) train; returns the number of trainable weights.

    Raises:
        ValueError: For an unknown mode, an ensemble, ``encoder`` on a task without an image encoder, or a mode
            other than ``all`` on a task that does not train by gradients (KF-RMLP's EKF updates every weight
            at once).
    """
    if mode not in FINETUNE_MODES:
        raise ValueError(f"fine-tune mode must be one of {list(FINETUNE_MODES)}, got {mode!r}")
    if isinstance(getattr(task, "members", None), nn.ModuleList):
        # its members train one after another on their own resamples (ensemble_training), not in one fit
        raise ValueError(f"{type(task).__name__} is an ensemble: it transfers zero-shot only (--k '[]')")
    if mode != "all" and not getattr(task, "automatic_optimization", True):
        raise ValueError(f"{type(task).__name__} is not trained by gradients: it fine-tunes in mode 'all' only")
    task.requires_grad_(mode == "all")
    if mode == "encoder":
        encoder = getattr(task, "encoder", None)
        if not isinstance(encoder, nn.Module):
            raise ValueError(
                f"{type(task).__name__} has no image encoder (it reads cached features): fine-tune 'adapt' or 'all'"
            )
        encoder.requires_grad_(True)
    elif mode == "adapt":
        layers = [m for m in task.modules() if isinstance(m, _NORM_LAYERS)] + first_image_layers(task)
        if not layers:
            raise ValueError(f"{type(task).__name__} has no normalisation layer or first image layer to adapt")
        for layer in layers:
            layer.requires_grad_(True)
    return sum(p.numel() for p in task.parameters() if p.requires_grad)
