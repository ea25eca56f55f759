"""Every read of a task checkpoint, and the writes of the checkpoints Lightning does not write itself.

One place decides how files are trusted and what a bad one says: every file is read with
``torch.load(..., weights_only=True)`` (or as safetensors), so no arbitrary object is ever unpickled, and
every failure is a :class:`~dlfd_lightning.core.errors.CheckpointError` of one paragraph naming the file, the
argument it came from and what is wrong, which the CLI prints without a traceback.

The io layer in one list (each module has one job):

- :mod:`~dlfd_lightning.io.format`: what a checkpoint records (:data:`~dlfd_lightning.io.format.CHECKPOINT_FORMAT`,
  its task class, its data spec) and the check that this version can read it;
- :mod:`~dlfd_lightning.io.weights`: state dicts of any file (Lightning checkpoint, safetensors) into a backbone;
- this module: :func:`read_checkpoint` (a task checkpoint or a zoo entry as a dict), :func:`load_task`,
  :func:`write_task_checkpoint` (a task built outside ``Trainer.fit``), :func:`write_calibrated_checkpoint`;
- :mod:`~dlfd_lightning.io.encoders`: a trained task's frozen encoder and fusion, and the encoder's identity;
- :mod:`~dlfd_lightning.io.convert`: checkpoints of formats 1 and 2 rewritten in the current one;
- :mod:`~dlfd_lightning.io.zoo` and :mod:`~dlfd_lightning.io.zoo_registry`: the zoo's store and its entries
  (read from each entry's ``entry.json``: :mod:`~dlfd_lightning.io.zoo_entry`; their cards:
  :mod:`~dlfd_lightning.io.zoo_cards`; ``zoo export``: :mod:`~dlfd_lightning.io.zoo_export`);
  :mod:`~dlfd_lightning.io.pretrained`: an entry built as its task.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final

import torch
from torch import nn

from dlfd_lightning.core.distributed import barrier, is_writer
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.files import atomic_path
from dlfd_lightning.core.spec import ARM2_STATE
from dlfd_lightning.io.format import FORMAT_KEY, TASK_CLASS_KEY, ZOO_PREFIX, check_format, import_task_class
from dlfd_lightning.io.weights import load_weights_only
from dlfd_lightning.io.zoo import read_entry

__all__ = ["load_task", "read_checkpoint", "write_calibrated_checkpoint", "write_task_checkpoint"]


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


def write_calibrated_checkpoint(source: str | Path, parts: Mapping[str, nn.Module]) -> Path:
    """Copy the checkpoint ``source`` beside itself as ``<stem>-calibrated.ckpt``, with what validation chose.

    Args:
        source: a task's checkpoint (kept as it is).
        parts: state-dict prefix -> the task's submodule whose buffers validation set: ``bands.`` (the band's
            :class:`~dlfd_lightning.evaluation.bands.Bands`), ``online_settings.`` (the online rule).

    Returns:
        The path written.
    """
    source = Path(source)
    checkpoint = read_checkpoint(source)
    for prefix, module in parts.items():
        checkpoint["state_dict"].update({k: v.detach().cpu() for k, v in module.state_dict(prefix=prefix).items()})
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
    checkpoint = load_weights_only(path, f"{role} {path} cannot be read as a checkpoint with weights_only=True")
    hparams = checkpoint.get("hyper_parameters") if isinstance(checkpoint, Mapping) else None
    state = checkpoint.get("state_dict") if isinstance(checkpoint, Mapping) else None
    if not isinstance(hparams, Mapping) or not isinstance(state, Mapping):
        raise CheckpointError(
            f"{role} {path} is not a Lightning checkpoint (it has no hyper_parameters and state_dict)"
        )
    return dict(checkpoint)


_V1_SPEC_KEYS: Final = ("num_views", "in_chans", "state_dim", "calibration_dim", "window", "views", "image_size")


_V1_CLASS_PATHS: Final = {"dlfd_lightning.tasks.ekf.KFRMLPTask": "dlfd_lightning.tasks.kf_rmlp.KFRMLPTask"}


# state_dim of format 1 -> the state fields it stood for (Arm 2 pose and joints, then velocity, then Arm 1)
_V1_STATE_FIELDS: Final = {
    13: ARM2_STATE,
    20: (*ARM2_STATE, ("arm2_velocity", 7)),
    26: (*ARM2_STATE, ("arm1_pose", 7), ("arm1_joints", 6)),
    33: (*ARM2_STATE, ("arm2_velocity", 7), ("arm1_pose", 7), ("arm1_joints", 6)),
}
