"""Checkpoints of older formats (1, 2) rewritten in the current one, predicting the same poses."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Final

import torch
from torch import Tensor

from dlfd_lightning.core.constants import MIN_STD
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.files import atomic_path
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.io.checkpoints import _V1_CLASS_PATHS, _V1_SPEC_KEYS, _V1_STATE_FIELDS, _read_lightning_checkpoint
from dlfd_lightning.io.format import CHECKPOINT_FORMAT, FORMAT_KEY, NORMALIZER_PREFIX, check_format

_V1_FEATURE_KEYS: Final = ("feature_dim", "encoder_hash")


def convert_checkpoint(source: str | Path, target: str | Path) -> Path:
    """Rewrite a checkpoint of format 1 or 2 in the current format, predicting exactly what it predicted.

    Format 1 had the data shapes as separate hyperparameters: they are gathered into ``spec``. Formats 1 and 2
    predicted ``current pose + delta_mean + output * delta_std``; format 3 predicts a baseline plus
    ``output * residual_std``. With ``residual_to="persistence"`` (the current pose) and ``residual_std =
    delta_std``, adding ``delta_mean / delta_std`` to the output layer's bias gives the same poses. The other
    weights, the optimizer state and the statistics are kept. The target is written atomically and never
    overwrites the source.

    Returns:
        The target path.

    Raises:
        CheckpointError: If the source is unreadable or of the current format, the target exists, or the old
            model had a mean delta on a dimension without spread (no bias can carry it).
    """
    source, target = Path(source), Path(target)
    name = f"checkpoint {source}"
    if target.exists() or target.resolve() == source.resolve():
        raise CheckpointError(f"convert: target {target} exists; give a new file name (the source is kept)")
    checkpoint = _read_lightning_checkpoint(source, "checkpoint")
    version = checkpoint.get(FORMAT_KEY)
    if version not in (1, 2):
        check_format(checkpoint, name)  # names a missing or newer format
        raise CheckpointError(f"convert: {name} is of format {CHECKPOINT_FORMAT} already")
    hparams = dict(checkpoint["hyper_parameters"])
    if version == 1:
        hparams = _v1_spec(hparams, name)
    if hparams.get("_class_path") in _V1_CLASS_PATHS:
        hparams["_class_path"] = _V1_CLASS_PATHS[hparams["_class_path"]]
    hparams["residual_to"] = "persistence"
    checkpoint["state_dict"] = _delta_as_residual(dict(checkpoint["state_dict"]), name)
    checkpoint["hyper_parameters"] = hparams
    checkpoint[FORMAT_KEY] = CHECKPOINT_FORMAT
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(target) as tmp, tmp.open("xb") as file:
        torch.save(checkpoint, file)
    return target


def _v1_spec(hparams: dict[str, Any], name: str) -> dict[str, Any]:
    """Format-1 hyperparameters with their data shapes gathered into ``spec``."""
    missing = [key for key in _V1_SPEC_KEYS if key not in hparams]
    if missing:
        raise CheckpointError(f"convert: {name} lacks the format-1 hyperparameters {missing}; it is no task checkpoint")
    old = {key: hparams.pop(key) for key in (*_V1_SPEC_KEYS, *_V1_FEATURE_KEYS) if key in hparams}
    state_dim = int(old["state_dim"])
    if state_dim not in _V1_STATE_FIELDS:
        raise CheckpointError(f"convert: {name} has state_dim {state_dim}, which no format-1 data served")
    spec = DataSpec(
        views=tuple(old["views"]),
        window=int(old["window"]),
        image_size=tuple(old["image_size"]),
        in_chans=int(old["in_chans"]),
        state_fields=_V1_STATE_FIELDS[state_dim],
        calibration_dim=int(old["calibration_dim"]),
        # only the tasks that read cached features had these two
        feature_dim=int(old.get("feature_dim", 0)),
        encoder_hash=str(old.get("encoder_hash", "")),
    )
    hparams["spec"] = spec.to_dict()
    return hparams


def _delta_as_residual(state: dict[str, Tensor], name: str) -> dict[str, Tensor]:
    """The state dict of a delta model (formats 1, 2) as that of a residual-to-persistence model (format 3)."""
    mean_key, std_key = f"{NORMALIZER_PREFIX}delta_mean", f"{NORMALIZER_PREFIX}delta_std"
    if mean_key not in state or std_key not in state:
        raise CheckpointError(f"convert: {name} has no {mean_key} and {std_key}; it is no task checkpoint")
    mean, std = state.pop(mean_key).to(torch.float64), state.pop(std_key).to(torch.float64)  # (7,) each
    varies = std > MIN_STD
    if bool((~varies & (mean.abs() > 1e-12)).any()):
        raise CheckpointError(
            f"convert: {name} adds a constant delta {mean.tolist()} on dimensions without spread {std.tolist()}; "
            "no output bias can carry it: train the model again"
        )
    # the output layer: the last bias of 7 of the head (CNN and recurrent tasks) or the RMLP (KF-RMLP)
    outputs = [
        k for k, v in state.items() if k.startswith(("head.", "rmlp.")) and k.endswith(".bias") and v.shape == (7,)
    ]
    if not outputs:
        raise CheckpointError(
            f"convert: {name} has no output layer of 7 (a head. or rmlp. bias); it is no task checkpoint"
        )
    bias = state[outputs[-1]]
    shift = torch.where(varies, mean / torch.where(varies, std, torch.ones_like(std)), torch.zeros_like(mean))
    state[outputs[-1]] = (bias.to(torch.float64) + shift).to(bias.dtype)
    state[f"{NORMALIZER_PREFIX}residual_std"] = std[None, :]  # (H = 1, 7)
    return state
