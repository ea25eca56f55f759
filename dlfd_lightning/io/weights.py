"""Weights files read without unpickling: state dicts, Lightning checkpoints, safetensors, into a backbone."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from dlfd_lightning.core.errors import CheckpointError

# Leading key prefixes added by wrappers (DataParallel, LightningModule attributes); stripped when loading.
_WRAPPER_PREFIXES = ("module.", "model.", "backbone.")


# Top-level names of classification heads the backbones here no longer have; their keys in a weights file
# (e.g. a torchvision ImageNet checkpoint) are ignored rather than reported as unexpected.
_HEAD_NAMES = frozenset({"fc", "classifier", "head", "head_drop", "last_linear", "aux1", "aux2"})


def strip_prefix(state: Mapping[str, Tensor], prefix: str) -> dict[str, Tensor]:
    """The entries of ``state`` whose keys start with ``prefix``, with the prefix removed."""
    return {key[len(prefix) :]: value for key, value in state.items() if key.startswith(prefix)}


def load_backbone_weights(model: nn.Module, path: str | Path) -> None:
    """Load a local weights file into ``model`` in place, strictly except for dropped classifier heads.

    Accepted formats: a plain state dict saved with ``torch.save`` (read with ``weights_only=True``, so no
    arbitrary objects are unpickled), a Lightning-style checkpoint dict with a ``state_dict`` key, or a
    ``.safetensors`` file (recognised by its header, whatever its suffix). The leading prefixes
    ``module.``, ``model.`` and ``backbone.`` are stripped where the model has no key with them, and keys
    of classification heads the backbone no longer has (``fc.*``, ``classifier.*``, ``head.*``,
    ``aux1.*``, ...) are ignored, so a torchvision or timm classification checkpoint loads as is.

    Args:
        model: The backbone to fill.
        path: The weights file.

    Raises:
        CheckpointError: ``path`` is not a file, the file cannot be read as weights, or a parameter is
            missing, unexpected or has another shape than in the model; the message names the file and
            the parameter(s).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"backbone weights file not found: {path}")
    state = read_state_dict(path)
    target = model.state_dict()
    head_names = set(_HEAD_NAMES)
    # timm names each model's head in its pretrained config (e.g. 'head.fc'); trust it over the list above.
    # A str, or a tuple for distilled models (levit: 'head.linear', 'head_dist.linear').
    classifier = getattr(model, "pretrained_cfg", {}).get("classifier")
    classifiers = (classifier,) if isinstance(classifier, str) else classifier
    if isinstance(classifiers, (tuple, list)):
        head_names.update(str(name).split(".")[0] for name in classifiers)

    loaded: dict[str, Tensor] = {}
    unexpected: list[str] = []
    for key, value in state.items():
        stripped = _strip_wrapper_prefixes(key, target)
        if stripped in target:
            loaded[stripped] = value
        elif stripped.split(".")[0] not in head_names:
            unexpected.append(key)
    for key, value in loaded.items():
        if value.shape != target[key].shape:
            raise CheckpointError(
                f"weights file {path}: parameter {key!r} has shape {tuple(value.shape)} in the file but "
                f"{tuple(target[key].shape)} in the model; build the backbone with the arguments the "
                f"weights were trained with (in_chans, widths, ...)"
            )
    missing = [key for key in target if key not in loaded]
    if missing or unexpected:
        raise CheckpointError(
            f"weights file {path} does not fit the {type(model).__name__} backbone: "
            f"missing parameters {_preview(missing)}, unexpected parameters {_preview(unexpected)}; "
            f"check the backbone name and arguments"
        )
    model.load_state_dict(loaded, strict=True)


def read_state_dict(path: Path) -> Mapping[str, Tensor]:
    """Read a state dict from a torch or safetensors file without unpickling arbitrary objects."""
    if _is_safetensors(path):
        from safetensors.torch import load_file  # imported on use: most reads are of torch files

        try:
            return load_file(str(path), device="cpu")
        except Exception as error:  # safetensors raises its own error types for corrupt files
            raise CheckpointError(f"weights file {path} is not a valid safetensors file: {error}") from error
    obj = load_weights_only(path, f"weights file {path} cannot be read as a torch state dict with weights_only=True")
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping) or not all(isinstance(value, Tensor) for value in obj.values()):
        raise CheckpointError(
            f"weights file {path} holds no state dict: expected a mapping of names to tensors, or a "
            f"checkpoint dict with a 'state_dict' key"
        )
    return obj


def _is_safetensors(path: Path) -> bool:
    """Return whether ``path`` starts like a safetensors file: an 8-byte header length, then a JSON object."""
    with path.open("rb") as file:
        head = file.read(9)
    if len(head) < 9 or head[8:9] != b"{":
        return False
    return 8 + int.from_bytes(head[:8], "little") <= path.stat().st_size


def _strip_wrapper_prefixes(key: str, target: Mapping[str, Tensor]) -> str:
    """Strip wrapper prefixes from ``key`` until it names a model key or has no such prefix left."""
    while key not in target:
        for prefix in _WRAPPER_PREFIXES:
            if key.startswith(prefix):
                key = key[len(prefix) :]
                break
        else:
            break
    return key


def _preview(keys: Sequence[str], limit: int = 5) -> str:
    """Return up to ``limit`` keys for an error message, with a count of the rest."""
    if not keys:
        return "none"
    shown = ", ".join(repr(key) for key in keys[:limit])
    rest = len(keys) - limit
    return f"{shown} and {rest} more" if rest > 0 else shown


def load_weights_only(path: Path, failure: str) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU; any failure is a CheckpointError starting ``failure``."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # UnpicklingError, RuntimeError, EOFError, ... depending on the damage
        raise CheckpointError(
            f"{failure}: the file is damaged, truncated, holds objects other than tensors and plain data, or is "
            f"no torch file ({type(err).__name__}: {first_line(err)}); save a state dict with torch.save, as "
            ".safetensors, or a Lightning checkpoint"
        ) from err


def first_line(err: BaseException) -> str:
    """The first line of an error's message: torch's unpickling errors run to a page."""
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__
