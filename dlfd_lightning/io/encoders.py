"""A trained task's image encoder and fusion, read from its checkpoint, and what identifies an encoder."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.io.checkpoints import read_checkpoint
from dlfd_lightning.io.format import ENCODER_PREFIX, FUSION_PREFIX, NORMALIZER_PREFIX, checkpoint_spec, encoder_hparams
from dlfd_lightning.io.weights import first_line, strip_prefix
from dlfd_lightning.models.encoder import FrozenEncoder, ViewEncoder


def encoder_hash(source: nn.Module | Mapping[str, Tensor], hparams: Mapping[str, Any] | None = None) -> str:
    """The identity of an encoder: sha256 of its state-dict tensors and its architecture.

    Equal weights and architecture give the equal hash whether the encoder sits in a live task or was read
    back from its checkpoint, so a head trained on features can check that it meets the same encoder's.

    Args:
        source: A task that owns an ``encoder`` (its ``hparams`` are then used when ``hparams`` is None), a
            :class:`~dlfd_lightning.models.encoder.ViewEncoder`, or the encoder's state dict with keys
            relative to the encoder (as ``ViewEncoder.state_dict()`` gives them).
        hparams: Hyperparameters of the task: :data:`ENCODER_HPARAMS` and the spec's ``in_chans`` are used,
            missing ones are left out.

    Returns:
        64 hex digits.

    Raises:
        CheckpointError: If ``source`` is a task without an image encoder.
    """
    if isinstance(source, nn.Module):
        if hasattr(source, "encoder"):
            owned = source.encoder
            if not isinstance(owned, nn.Module):
                raise CheckpointError(f"{type(source).__name__} has no image encoder (encoder is {owned!r})")
            if hparams is None:
                hparams = getattr(source, "hparams", None)
            source = owned
        state: Mapping[str, Tensor] = source.state_dict()
    else:
        state = source
    hparams = hparams or {}
    arch: dict[str, Any] = encoder_hparams(hparams)
    spec = hparams.get("spec")
    if isinstance(spec, (Mapping, DataSpec)):
        arch["in_chans"] = int(spec["in_chans"] if isinstance(spec, Mapping) else spec.in_chans)
    digest = hashlib.sha256(json.dumps(arch, sort_keys=True, separators=(",", ":")).encode("utf-8"))
    for name in sorted(state):
        tensor = state[name].detach().cpu().contiguous()
        digest.update(f"{name}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
        # through a byte view: numpy has no bfloat16, and the bytes are what decide the outputs
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def load_encoder(
    path: str | Path, role: str = "encoder_ckpt", batch_size: int = 256, device: str | None = None
) -> tuple[FrozenEncoder, DataSpec]:
    """Rebuild the frozen image encoder of a trained task from its checkpoint.

    The encoder is built from the checkpoint's hyperparameters (``backbone``, ``backbone_kwargs``,
    ``shared_encoder`` and the spec's views and channels) and filled strictly from the ``encoder.*``
    weights, so any task that owns a ViewEncoder (CNNRegressionTask, RecurrentTask with a backbone) can
    serve.

    Args:
        path: A checkpoint of a task with an ``encoder`` (e.g. ``last.ckpt`` of an F-CNN fit).
        role: The argument it came from, for messages.
        batch_size: Frames per forward pass when encoding.
        device: Where it encodes (see :class:`~dlfd_lightning.models.encoder.FrozenEncoder`).

    Returns:
        The frozen encoder (its ``identity`` is :func:`encoder_hash`) and the spec of the data it was
        trained on.

    Raises:
        CheckpointError: As :func:`read_checkpoint`, or if the task has no image encoder or its weights do
            not fit its hyperparameters.
    """
    source = f"{role} {path}"
    checkpoint = read_checkpoint(path, role)
    hparams = checkpoint["hyper_parameters"]
    arch = encoder_hparams(hparams)
    spec = checkpoint_spec(checkpoint, source)
    if arch.get("backbone") is None:
        raise CheckpointError(
            f"{source} holds no image encoder (its task has backbone=None: a head trained on features); give "
            "the checkpoint of the CNN that wrote those features"
        )
    weights = strip_prefix(checkpoint["state_dict"], ENCODER_PREFIX)
    try:
        encoder = ViewEncoder(
            spec.num_views,
            spec.in_chans,
            str(arch["backbone"]),
            arch.get("backbone_kwargs"),
            shared=bool(arch.get("shared_encoder", True)),
        )
        encoder.load_state_dict(weights, strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise CheckpointError(f"{source}: cannot rebuild its encoder from the checkpoint ({first_line(err)})") from err
    identity = encoder_hash(encoder, hparams)
    frozen = FrozenEncoder(encoder, spec.views, identity, batch_size=batch_size, device=device, source=source)
    return frozen, spec


def read_fusion(
    path: str | Path, role: str = "encoder_ckpt"
) -> tuple[dict[str, Tensor], dict[str, Tensor], dict[str, Any]]:
    """The trained AUG fusion of a task checkpoint, the statistics it standardised with, its hyperparameters.

    Returns:
        The fusion weights (``fusion.*``) and the normaliser buffers (``normalizer.*``), prefixes removed, and
        the task's hyperparameters.

    Raises:
        CheckpointError: As :func:`read_checkpoint`, or if the checkpoint holds no fusion.
    """
    checkpoint = read_checkpoint(path, role)
    weights = strip_prefix(checkpoint["state_dict"], FUSION_PREFIX)
    if not weights:
        raise CheckpointError(f"{role} {path} holds no fusion weights (fusion.*); give the CNN's checkpoint")
    statistics = strip_prefix(checkpoint["state_dict"], NORMALIZER_PREFIX)
    return weights, statistics, dict(checkpoint["hyper_parameters"])
