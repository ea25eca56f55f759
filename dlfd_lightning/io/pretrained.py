"""A zoo entry built as its task: ``load_pretrained("NAME")``."""

from __future__ import annotations

from typing import Any

import torch

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.io.checkpoints import read_checkpoint
from dlfd_lightning.io.encoders import load_encoder
from dlfd_lightning.io.format import ZOO_PREFIX, import_task_class
from dlfd_lightning.io.zoo import get_weights
from dlfd_lightning.io.zoo_registry import Weights


def load_pretrained(name: str) -> Any:
    """The zoo entry ``name`` as its task, in eval mode, on the CPU; ``task.spec`` is the input it expects.

    Raises:
        CheckpointError: For an unknown name, a missing or altered file, or a file whose task or format is
            not the registry's.
    """
    weights = get_weights(name)
    checkpoint = read_checkpoint(f"{ZOO_PREFIX}{weights.name}", f"zoo entry {weights.name!r}")
    hparams = {k: v for k, v in checkpoint["hyper_parameters"].items() if k != "init_from"}  # its weights are here
    cls = import_task_class(weights.task_class, f"zoo entry {weights.name!r}")
    # the files keep the flat settings of their release (their bytes are checked): the task reads them in groups
    task = cls.from_hparams(hparams, f"zoo entry {weights.name!r}", strict=False)
    task.on_load_checkpoint(checkpoint)  # as load_from_checkpoint does: checks, and the filter state of KF-RMLP
    task.load_state_dict(checkpoint["state_dict"], strict=True)
    spec = task.spec
    if tuple(spec.views) != weights.views or spec.window != weights.window or spec.horizon != weights.horizon:
        raise CheckpointError(
            f"zoo entry {weights.name!r}: its file was built for views {list(spec.views)}, window {spec.window}, "
            f"horizon {spec.horizon}; the registry says {list(weights.views)}, {weights.window}, {weights.horizon}"
        )
    if spec.serves_features:
        _check_encoder_link(weights, spec)
    return task.eval().requires_grad_(False).to(torch.device("cpu"))


def _check_encoder_link(weights: Weights, spec: DataSpec) -> None:
    """Refuse a feature model whose registry entry names no encoder, or one whose features are not its own."""
    if weights.encoder is None:
        raise CheckpointError(
            f"zoo entry {weights.name!r} reads cached features but the registry names no encoder entry for them"
        )
    identity = load_encoder(f"{ZOO_PREFIX}{weights.encoder}", f"zoo entry {weights.name!r}'s encoder")[0].identity
    if identity != spec.encoder_hash:
        raise CheckpointError(
            f"zoo entry {weights.name!r} was trained on the features of encoder {spec.encoder_hash[:12]}, but its "
            f"encoder entry {weights.encoder!r} is {identity[:12]}"
        )
