"""The model zoo: named trained models, shipped in the repository's ``zoo/`` folder, verified, loaded without pickle.

Every entry is one folder of ``zoo/``: ``weights.safetensors`` (the task's tensors, with its class and
hyperparameters as the file's string metadata: nothing is unpickled), ``entry.json`` (its facts: the file's
sha256, task, views, shapes, figures, online rule and the card's prose; :mod:`~dlfd_lightning.io.zoo_entry`),
its card ``README.md`` rendered from that file, ``check.json`` and the ``config.yaml`` it was trained with. The
registry (:data:`~dlfd_lightning.io.zoo_registry.REGISTRY`, one :class:`Weights` per ``entry.json``, in the
style of torchvision's weight enums) names each file with its sha256; loading refuses a file whose bytes differ.

The folder is package data (``dlfd_lightning.zoo_files``, mapped onto ``zoo/`` by ``pyproject.toml``), so
an installed package finds it wherever it runs; ``DLFD_ZOO_DIR`` points elsewhere (a folder of the same
layout, whose ``entry.json`` files are then the registry). An entry with a ``url`` and no file is downloaded to
``<cache>/zoo`` on first use and verified the same way.

    from dlfd_lightning import load_pretrained
    from dlfd_lightning.io.zoo import list_pretrained
    list_pretrained()                               # ['dense_ensemble_dlfd_p1', ...]
    task = load_pretrained("fcnn_synthetic_p1p2")  # eval mode, its DataSpec in task.spec

This module is the store's torch side (reading and writing an entry's tensors, its check input); it re-exports
the torch-free rest: the registry and the zoo folder (:mod:`~dlfd_lightning.io.zoo_registry`) and the sha256
check (:mod:`~dlfd_lightning.io.zoo_verify`). :mod:`~dlfd_lightning.io.pretrained` builds an entry's task.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final, Protocol

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.files import atomic_path
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.io.format import CHECKPOINT_FORMAT, class_path_of
from dlfd_lightning.io.weights import read_state_dict
from dlfd_lightning.io.zoo_registry import (
    REGISTRY,
    WEIGHTS_FILE,
    ZOO_DIR_VARIABLE,
    ZOO_PACKAGE,
    Weights,
    get_weights,
    list_pretrained,
    zoo_dir,
)
from dlfd_lightning.io.zoo_verify import file_sha256, verify

__all__ = [
    "REGISTRY",
    "WEIGHTS_FILE",
    "ZOO_DIR_VARIABLE",
    "ZOO_PACKAGE",
    "ExportableTask",
    "Weights",
    "check_input",
    "check_output",
    "entry_metadata",
    "file_sha256",
    "get_weights",
    "list_pretrained",
    "read_entry",
    "save_entry",
    "verify",
    "zoo_dir",
]


OPTIMIZER_PREFIX: Final = "optimizer_state."
"""Weights-file keys of the optimizer state a task's predictions need (KF-RMLP's band: its filter's ``P``)."""


class ExportableTask(Protocol):
    """What :func:`save_entry` needs of a task (every :class:`~dlfd_lightning.tasks.base.PoseTask` has it)."""

    def state_dict(self) -> Mapping[str, torch.Tensor]:
        """The task's tensors."""

    def prediction_optimizer_state(self) -> dict[str, Any] | None:
        """The optimizer state its predictions need (KF-RMLP's filter), else None."""


def entry_metadata(path: str | Path) -> dict[str, Any]:
    """The task class, hyperparameters and format a weights file records (read without loading its tensors)."""
    with safe_open(str(path), framework="pt") as file:
        meta = file.metadata() or {}
    try:
        return {
            "task_class": meta["task_class"],
            "hyper_parameters": json.loads(meta["hyper_parameters"]),
            "format": int(meta["format"]),
            **({"optimizer_param_groups": meta["optimizer_param_groups"]} if "optimizer_param_groups" in meta else {}),
        }
    except (KeyError, ValueError) as err:
        raise CheckpointError(f"{path}: not a zoo weights file of this package (metadata {sorted(meta)})") from err


def save_entry(task: ExportableTask, folder: str | Path) -> tuple[Path, str]:
    """Write ``task``'s tensors and hyperparameters as ``<folder>/weights.safetensors``; return (path, sha256).

    Beside the state dict the file holds the optimizer state the task's predictions need, if any
    (:meth:`~dlfd_lightning.tasks.base.PoseTask.prediction_optimizer_state`: KF-RMLP's filter, whose
    covariance ``P`` gives its band), as ``optimizer_state.*`` tensors; covariances are stored in float32
    (half the bytes; the band moves by a relative 1e-7) and loaded back as float64. The file is what the
    entry's ``entry.json`` then names by its sha256 (``zoo export`` writes it there).
    """
    hparams = {k: v for k, v in dict(getattr(task, "hparams", {})).items() if not k.startswith("_")}
    metadata = {
        "task_class": class_path_of(task),
        "hyper_parameters": json.dumps(hparams),
        "format": str(CHECKPOINT_FORMAT),
    }
    tensors = {k: v.detach().cpu().contiguous() for k, v in task.state_dict().items()}
    optimizer_state = task.prediction_optimizer_state()
    if optimizer_state is not None:
        flat, metadata["optimizer_param_groups"] = _flatten_optimizer_state(optimizer_state)
        tensors.update(flat)
    target = Path(folder) / WEIGHTS_FILE
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(target) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
    target.chmod(0o644)  # package data: readable by whoever installs it
    return target, file_sha256(target)


def _flatten_optimizer_state(state: Mapping[str, Any]) -> tuple[dict[str, torch.Tensor], str]:
    """An optimizer's ``state_dict()`` as named tensors (numbers as 0-d ones) and its param groups as JSON."""
    tensors = {}
    for index, entry in state["state"].items():
        for key, value in entry.items():
            name = f"{OPTIMIZER_PREFIX}{index}.{key}"
            if isinstance(value, torch.Tensor):
                value = value.detach().cpu()
                tensors[name] = (value.float() if key == "covariance" else value).contiguous()
            elif isinstance(value, int | float):
                tensors[name] = torch.tensor(value, dtype=torch.int64 if isinstance(value, int) else torch.float64)
            else:
                raise TypeError(f"optimizer state {name} is a {type(value).__name__}: a weights file holds tensors")
    return tensors, json.dumps(state["param_groups"])


def _unflatten_optimizer_state(tensors: Mapping[str, torch.Tensor], param_groups: str) -> dict[str, Any]:
    """The inverse of :func:`_flatten_optimizer_state`: an optimizer ``state_dict()``."""
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        index, _, key = name.removeprefix(OPTIMIZER_PREFIX).partition(".")
        state.setdefault(int(index), {})[key] = value if value.dim() else value.item()
    return {"state": state, "param_groups": json.loads(param_groups)}


def read_entry(name: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The verified state dict and metadata (:func:`entry_metadata`) of zoo entry ``name``.

    The metadata's ``optimizer_state`` is the optimizer state the file holds for the task's predictions
    (an optimizer ``state_dict()``), else None.

    Raises:
        CheckpointError: For an unknown name, a missing or altered file, or a file of another format.
    """
    weights = get_weights(name)
    path = verify(weights.name)
    meta = entry_metadata(path)
    if meta["task_class"] != weights.task_class or meta["format"] != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"zoo entry {weights.name!r}: {path} holds a {meta['task_class']} of format {meta['format']}; the "
            f"registry expects a {weights.task_class} of format {CHECKPOINT_FORMAT}"
        )
    tensors = dict(read_state_dict(path))
    optimizer = {k: tensors.pop(k) for k in [k for k in tensors if k.startswith(OPTIMIZER_PREFIX)]}
    groups = meta.pop("optimizer_param_groups", None)
    meta["optimizer_state"] = _unflatten_optimizer_state(optimizer, groups) if groups is not None else None
    return tensors, meta


CHECK_FILE: Final = "check.json"
"""The entry's output on :func:`check_input`, committed beside its weights: the regression test's reference."""


CHECK_RTOL: Final = 1e-4
"""Relative tolerance of an entry's output on :func:`check_input` against its ``check.json``.

The networks run in float32, and another CPU (another SIMD width sums in another order) moves their outputs
by a few 1e-6 of their size; a wrong weight, statistic or view order moves them by far more.
"""


CHECK_ATOL: Final = 1e-6
"""Absolute tolerance beside :data:`CHECK_RTOL`, for output elements near zero (quaternion components)."""


def check_input(spec: DataSpec, batch: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    """A fixed batch of ``batch`` windows for ``spec`` (seeded noise of the right shapes and dtypes).

    Not a realistic input: a reproducible one, on which a model's output must not change between versions.
    """
    g = torch.Generator().manual_seed(seed)
    n, v = spec.window, spec.num_views
    if spec.serves_features:
        images = torch.randn(batch, n, v, spec.feature_dim, generator=g)  # (B, N, V, F)
    else:
        images = torch.randint(0, 256, (batch, n, v, spec.in_chans, *spec.image_size), generator=g, dtype=torch.uint8)
    quat = torch.nn.functional.normalize(torch.randn(batch, 4, generator=g, dtype=torch.float64), dim=-1)
    pose = torch.cat([quat, torch.randn(batch, 3, generator=g, dtype=torch.float64)], dim=-1)  # (B, 7)
    step = torch.cat([torch.zeros(batch, 4, dtype=torch.float64), 0.01 * torch.randn(batch, 3, generator=g)], -1)
    return {
        K.IMAGES: images,
        K.STATE: torch.randn(batch, n, spec.state_dim, generator=g),
        K.CALIBRATION: torch.randn(batch, v, spec.calibration_dim, generator=g),
        K.PAD_MASK: torch.zeros(batch, n, dtype=torch.bool),
        K.CURRENT_POSE: pose,
        K.PREVIOUS_POSE: pose - step,
        K.LAST_COMMAND: pose + step,
        K.TRIAL: torch.zeros(batch, dtype=torch.int64),
        K.TIME: torch.arange(batch),
    }


def check_output(task: Any) -> list[list[list[float]]]:
    """The (B, H, 7) poses ``task`` predicts for :func:`check_input` of its spec, as nested lists."""
    with torch.no_grad():
        out = task.predict_step(check_input(task.spec), 0)
    return out[K.PRED_POSE].double().tolist()
