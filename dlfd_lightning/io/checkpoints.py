"""Every read of a checkpoint or weights file, and what identifies an encoder.

One place decides how files are trusted and what a bad one says: every file is read with
``torch.load(..., weights_only=True)`` (or as safetensors), so no arbitrary object is ever unpickled, and
every failure is a :class:`~dlfd_lightning.core.errors.CheckpointError` of one paragraph naming the file, the
argument it came from and what is wrong, which the CLI prints without a traceback.

- :func:`read_checkpoint`: a task checkpoint as a dict, its format checked (:data:`CHECKPOINT_FORMAT`).
- :func:`checkpoint_spec`: the :class:`~dlfd_lightning.core.spec.DataSpec` a checkpointed task was built for.
- :func:`strip_prefix`: the weights of one submodule (``encoder.``, ``fusion.``) of a state dict.
- :func:`load_encoder`: a trained task's image encoder, frozen, as the feature cache's encode function.
- :func:`read_fusion`: the trained AUG fusion of an encoder task (the fixed latent of KF-RMLP).
- :func:`encoder_hash`: the identity of an encoder (weights and architecture).
- :func:`load_backbone_weights`: a local weights file (state dict, Lightning checkpoint, safetensors) into
  a backbone.
- :func:`convert_checkpoint`: a checkpoint of format 1 or 2 rewritten as the current format.
- :func:`write_task_checkpoint`: a task built outside ``Trainer.fit`` (an ensemble) as a Lightning checkpoint.
- :func:`write_calibrated_checkpoint`: a copy of a checkpoint with a task's calibrated band.
"""

from __future__ import annotations

import hashlib
import importlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import torch
from torch import Tensor, nn

from dlfd_lightning.core.constants import MIN_STD
from dlfd_lightning.core.distributed import barrier, is_writer
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.files import atomic_path
from dlfd_lightning.models.encoder import FrozenEncoder, ViewEncoder
from dlfd_lightning.core.spec import ARM2_STATE, DataSpec

__all__ = [
    "CHECKPOINT_FORMAT",
    "ENCODER_HPARAMS",
    "FORMAT_KEY",
    "TASK_CLASS_KEY",
    "checkpoint_spec",
    "convert_checkpoint",
    "encoder_hash",
    "load_backbone_weights",
    "load_encoder",
    "read_checkpoint",
    "read_fusion",
    "strip_prefix",
    "write_calibrated_checkpoint",
    "write_task_checkpoint",
]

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
"""The task hyperparameters that, with the weights and the spec's ``in_chans``, decide what an encoder computes."""

ENCODER_PREFIX: Final = "encoder."
FUSION_PREFIX: Final = "fusion."
NORMALIZER_PREFIX: Final = "normalizer."

# Leading key prefixes added by wrappers (DataParallel, LightningModule attributes); stripped when loading.
_WRAPPER_PREFIXES = ("module.", "model.", "backbone.")
# Top-level names of classification heads the backbones here no longer have; their keys in a weights file
# (e.g. a torchvision ImageNet checkpoint) are ignored rather than reported as unexpected.
_HEAD_NAMES = frozenset({"fc", "classifier", "head", "head_drop", "last_linear", "aux1", "aux2"})


def read_checkpoint(path: str | Path, role: str = "checkpoint") -> dict[str, Any]:
    """Read a task checkpoint without unpickling objects, and check that this version can use it.

    Args:
        path: The ``.ckpt`` file, or ``zoo:NAME``: a model zoo entry, verified against its sha256 and read
            from its safetensors file (the same dict, without Lightning's training state; its
            ``optimizer_states`` only where the task's predictions need them: KF-RMLP's filter).
        role: The argument it came from (``ckpt_path``, ``encoder_ckpt``, ...), named in every message.

    Returns:
        The checkpoint dict (``state_dict``, ``hyper_parameters``, ``dlfd_format`` and Lightning's keys).

    Raises:
        CheckpointError: If the file is missing, not readable with ``weights_only=True`` (damaged,
            truncated, not a checkpoint), not a Lightning checkpoint, not written by dlfd_lightning, or of
            another format (format 1 names the converter); for a zoo entry, as
            :func:`dlfd_lightning.io.zoo.read_entry`.
    """
    if str(path).startswith(ZOO_PREFIX):
        from dlfd_lightning.io.zoo import read_entry  # the zoo reads this module's format: imported on use

        state, meta = read_entry(str(path))
        optimizer = meta["optimizer_state"]
        return {
            "state_dict": state,
            "hyper_parameters": meta["hyper_parameters"],
            FORMAT_KEY: meta["format"],
            TASK_CLASS_KEY: meta["task_class"],
            **({"optimizer_states": [optimizer]} if optimizer is not None else {}),
        }
    checkpoint = _read_lightning_checkpoint(Path(path), role)
    check_format(checkpoint, f"{role} {path}")
    return checkpoint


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


def load_task(path: str | Path, role: str = "checkpoint") -> Any:
    """The task a checkpoint holds, built by the class it records, on the CPU.

    Raises:
        CheckpointError: As :func:`read_checkpoint`, or if the checkpoint does not say which task wrote it.
    """
    checkpoint = read_checkpoint(path, role)
    class_path = checkpoint.get(TASK_CLASS_KEY) or checkpoint["hyper_parameters"].get("_class_path")
    if not isinstance(class_path, str):
        raise CheckpointError(f"{role} {path} does not say which task wrote it; build the task and load its weights")
    return import_task_class(class_path, f"{role} {path}").load_from_checkpoint(path, map_location="cpu")


def write_task_checkpoint(task: nn.Module, path: str | Path) -> Path:
    """Write ``task`` (a LightningModule assembled outside ``Trainer.fit``) as a checkpoint Lightning loads.

    What ``load_from_checkpoint`` and ``Trainer.test(ckpt_path=...)`` read: the state dict, the
    hyperparameters (plain data) and the format stamp the task's ``on_save_checkpoint`` adds. Written
    atomically: an interrupted write leaves the previous file, or none.

    Returns:
        The path written.
    """
    import lightning

    checkpoint: dict[str, Any] = {
        "epoch": 0,
        "global_step": 0,
        "pytorch-lightning_version": lightning.__version__,
        "state_dict": task.state_dict(),
        "hyper_parameters": dict(getattr(task, "hparams", {})),
    }
    hook = getattr(task, "on_save_checkpoint", None)
    if callable(hook):
        hook(checkpoint)
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    return _save_checkpoint(checkpoint, target)


def write_calibrated_checkpoint(source: str | Path, bands: nn.Module) -> Path:
    """Copy the checkpoint ``source`` beside itself as ``<stem>-calibrated.ckpt``, with the band calibration.

    Args:
        source: a banded task's checkpoint (kept as it is).
        bands: the task's :class:`~dlfd_lightning.evaluation.bands.Bands` (its ``bands`` submodule), once calibrated.

    Returns:
        The path written.
    """
    source = Path(source)
    checkpoint = read_checkpoint(source)
    checkpoint["state_dict"].update({k: v.detach().cpu() for k, v in bands.state_dict(prefix="bands.").items()})
    return _save_checkpoint(checkpoint, source.with_name(f"{source.stem}-calibrated{source.suffix}"))


def _save_checkpoint(checkpoint: dict[str, Any], target: Path) -> Path:
    """``torch.save`` under a temporary name, renamed onto ``target``: readers never see half a file.

    In a multi-process run the global-zero process writes the (identical) checkpoint and every process
    returns once it is complete.
    """
    try:
        if is_writer():
            with atomic_path(target) as tmp, tmp.open("wb") as file:
                torch.save(checkpoint, file)
    finally:
        barrier()  # reached even when the write failed: the other ranks must not wait forever
    if not target.is_file():
        raise CheckpointError(f"{target} was not written (the writing process failed; see its error)")
    return target


def _read_lightning_checkpoint(path: Path, role: str) -> dict[str, Any]:
    """A Lightning checkpoint's dict, read with ``weights_only=True``, whatever its format."""
    if not path.is_file():
        raise CheckpointError(f"{role} {path} is not a file; give the .ckpt of a trained task (e.g. last.ckpt)")
    checkpoint = _load_weights_only(path, f"{role} {path} cannot be read as a checkpoint with weights_only=True")
    hparams = checkpoint.get("hyper_parameters") if isinstance(checkpoint, Mapping) else None
    state = checkpoint.get("state_dict") if isinstance(checkpoint, Mapping) else None
    if not isinstance(hparams, Mapping) or not isinstance(state, Mapping):
        raise CheckpointError(
            f"{role} {path} is not a Lightning checkpoint (it has no hyper_parameters and state_dict)"
        )
    return dict(checkpoint)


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


def strip_prefix(state: Mapping[str, Tensor], prefix: str) -> dict[str, Tensor]:
    """The entries of ``state`` whose keys start with ``prefix``, with the prefix removed."""
    return {key[len(prefix) :]: value for key, value in state.items() if key.startswith(prefix)}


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
    arch: dict[str, Any] = {k: hparams[k] for k in ENCODER_HPARAMS if k in hparams}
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
    spec = checkpoint_spec(checkpoint, source)
    if hparams.get("backbone") is None:
        raise CheckpointError(
            f"{source} holds no image encoder (its task has backbone=None: a head trained on features); give "
            "the checkpoint of the CNN that wrote those features"
        )
    weights = strip_prefix(checkpoint["state_dict"], ENCODER_PREFIX)
    try:
        encoder = ViewEncoder(
            spec.num_views,
            spec.in_chans,
            str(hparams["backbone"]),
            hparams.get("backbone_kwargs"),
            shared=bool(hparams.get("shared_encoder", True)),
        )
        encoder.load_state_dict(weights, strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise CheckpointError(f"{source}: cannot rebuild its encoder from the checkpoint ({_first_line(err)})") from err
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


# Format 1 -> 2 -----------------------------------------------------------------------------------------------

_V1_SPEC_KEYS: Final = ("num_views", "in_chans", "state_dim", "calibration_dim", "window", "views", "image_size")
_V1_FEATURE_KEYS: Final = ("feature_dim", "encoder_hash")
_V1_CLASS_PATHS: Final = {"dlfd_lightning.tasks.ekf.KFRMLPTask": "dlfd_lightning.tasks.kf_rmlp.KFRMLPTask"}
# state_dim of format 1 -> the state fields it stood for (Arm 2 pose and joints, then velocity, then Arm 1)
_V1_STATE_FIELDS: Final = {
    13: ARM2_STATE,
    20: (*ARM2_STATE, ("arm2_velocity", 7)),
    26: (*ARM2_STATE, ("arm1_pose", 7), ("arm1_joints", 6)),
    33: (*ARM2_STATE, ("arm2_velocity", 7), ("arm1_pose", 7), ("arm1_joints", 6)),
}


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


# Weights files ---------------------------------------------------------------------------------------------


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
    obj = _load_weights_only(path, f"weights file {path} cannot be read as a torch state dict with weights_only=True")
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


def _load_weights_only(path: Path, failure: str) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU; any failure is a CheckpointError starting ``failure``."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # UnpicklingError, RuntimeError, EOFError, ... depending on the damage
        raise CheckpointError(
            f"{failure}: the file is damaged, truncated, holds objects other than tensors and plain data, or is "
            f"no torch file ({type(err).__name__}: {_first_line(err)}); save a state dict with torch.save, as "
            ".safetensors, or a Lightning checkpoint"
        ) from err


def _first_line(err: BaseException) -> str:
    """The first line of an error's message: torch's unpickling errors run to a page."""
    text = str(err).strip().splitlines()
    return text[0] if text else type(err).__name__
