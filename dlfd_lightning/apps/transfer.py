r"""Transfer a trained model to camera views it was not trained on: zero-shot, fine-tuned on k trials, or not at all.

A model reads the views its :class:`~dlfd_lightning.core.spec.DataSpec` names, in that order, and nothing else is
ever fed to it silently: serving it other views takes an explicit map from each new view onto the model's
view it stands in for (:func:`map_views`). :func:`retarget` then gives the same weights a spec of the new
views, so every check downstream (data, checkpoints, the policy) holds the new model to them.

:func:`run_transfer` measures, on the new views' validation and test trials:

- ``zero-shot``: the model as it is, with the new views' calibration; and ``zero-shot, neutral calibration``:
  every view given the training views' mean calibration (standardised: zero), which tells what the
  calibration branch does with calibration it never saw;
- ``fine-tune <mode>`` with the first k training trials of the new views (:data:`FINETUNE_MODES`: ``adapt``,
  the normalisation layers and the first layer reading the images; ``encoder``, the image encoder;
  ``all``, every weight), each k of ``ks``;
- ``scratch``: the same architecture trained from its own initialisation on the same k trials, the same
  budget;

and beside them the three baselines. Each finished row is kept in ``<out>/rows/``; a re-run skips it.

    python -m dlfd_lightning transfer --from zoo:fcnn_dlfd_p1 --view_map '{p2_left: p1_left}' \
        --data.source.views '[p2_left]' --data.source.root ../shared/d-lfd
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Final, cast

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from torch import Tensor, nn

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError, DatasetError
from dlfd_lightning.core.files import atomic_path
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.datamodules.settings import flatten_settings
from dlfd_lightning.evaluation.baselines import BASELINES
from dlfd_lightning.evaluation.metrics import reported_steps, step_key
from dlfd_lightning.io.format import class_path_of, import_task_class

__all__ = [
    "FINETUNE_MODES",
    "NeutralCalibration",
    "TransferRow",
    "format_transfer_table",
    "map_views",
    "retarget",
    "run_transfer",
    "set_trainable",
]

log = logging.getLogger(__name__)

FINETUNE_MODES: Final = ("adapt", "encoder", "all")
"""What a fine-tune trains: ``adapt`` the normalisation layers (BatchNorm, their running statistics too) and the
first layer that reads the images; ``encoder`` the whole image encoder; ``all`` every weight."""

_NORM_LAYERS: Final = (nn.modules.batchnorm._BatchNorm, nn.LayerNorm, nn.GroupNorm)

ZERO_SHOT: Final = "zero-shot"
ZERO_SHOT_NEUTRAL: Final = "zero-shot, neutral calibration"
SCRATCH: Final = "scratch"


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
    copy = _fresh(task, views)
    copy.load_state_dict(task.state_dict(), strict=True)
    return copy


def _fresh(source: Any, views: Sequence[str]) -> Any:
    """The source's architecture for ``views``, from its own initialisation (statistics from its training data).

    Raises:
        CheckpointError: If ``views`` are not as many as the source's.
    """
    spec: DataSpec = source.spec
    if len(views) != spec.num_views:
        raise CheckpointError(f"the model reads {spec.num_views} views {list(spec.views)}; got {list(views)}")
    hparams = {k: v for k, v in dict(source.hparams).items() if not k.startswith("_") and k != "init_from"}
    hparams["spec"] = dataclasses.replace(spec, views=tuple(views)).to_dict()
    return import_task_class(class_path_of(source), "the model to transfer")(**hparams)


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


class NeutralCalibration(pl.Callback):
    """Give every evaluated window the training views' mean calibration (which the model standardises to zero).

    The zero-shot row beside it shows what the model makes of the new views' own calibration.
    """

    @staticmethod
    def _neutral(pl_module: pl.LightningModule, batch: dict[str, Tensor]) -> None:
        calibration = batch[K.CALIBRATION]  # (B, V, C)
        mean: Tensor = cast(Any, pl_module).normalizer.calibration_mean  # (C,)
        batch[K.CALIBRATION] = mean.to(calibration).expand_as(calibration).clone()

    def on_validation_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any,
                                  batch_idx: int, dataloader_idx: int = 0) -> None:  # fmt: skip
        """Replace the batch's calibration."""
        self._neutral(pl_module, batch)

    def on_test_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any,
                            batch_idx: int, dataloader_idx: int = 0) -> None:  # fmt: skip
        """Replace the batch's calibration."""
        self._neutral(pl_module, batch)


@dataclasses.dataclass
class TransferRow:
    """One line of the transfer table: how a model was obtained and what it scored.

    Attributes:
        name: ``zero-shot``, ``fine-tune <mode>``, ``scratch`` or a baseline's name.
        k: training trials of the new views it saw (0: none).
        trials: those trials.
        figures: ``{stage}/{predictor}/{metric}`` as the tasks log them, for ``val`` and ``test``.
        trainable: weights it trained (0: none).
        seconds: wall time of its training and evaluation.
    """

    name: str
    k: int = 0
    trials: list[int] = dataclasses.field(default_factory=list)
    figures: dict[str, float] = dataclasses.field(default_factory=dict)
    trainable: int = 0
    seconds: float = 0.0

    @property
    def key(self) -> str:
        """The row's file name in ``<out>/rows``."""
        return f"{self.name.replace(' ', '_').replace(',', '')}-k{self.k}"


def _figures(trainer: pl.Trainer, stage: str) -> dict[str, float]:
    return {k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith(f"{stage}/")}


def _trainer(folder: Path, accelerator: str, max_epochs: int = 1, patience: int | None = None,
             callbacks: Sequence[pl.Callback] = ()) -> pl.Trainer:  # fmt: skip
    """The Trainer of one row, logging under ``folder``.

    With ``patience`` (a training run) it keeps its best validation epoch as ``best.ckpt`` and stops early.
    """
    every = list(callbacks)
    if patience is not None:
        every.append(ModelCheckpoint(dirpath=folder / "checkpoints", filename="best", monitor="val/loss"))
        every.append(EarlyStopping(monitor="val/loss", patience=patience))
    return pl.Trainer(
        default_root_dir=folder,
        accelerator=accelerator,
        devices=1,
        max_epochs=max_epochs,
        callbacks=every,
        enable_model_summary=False,
        log_every_n_steps=1,
        num_sanity_val_steps=0,
    )


def _evaluate(
    task: Any, datamodule: pl.LightningDataModule, trainer: pl.Trainer, ckpt_path: str | None
) -> dict[str, float]:
    """The task's (or its checkpoint's) figures on the validation, then the test trials."""
    figures = {}
    trainer.validate(task, datamodule=datamodule, ckpt_path=ckpt_path, verbose=False)
    figures.update(_figures(trainer, "val"))
    trainer.test(task, datamodule=datamodule, ckpt_path=ckpt_path, verbose=False)
    figures.update(_figures(trainer, "test"))
    return figures


def run_transfer(
    source: Any,
    make_datamodule: Callable[[Mapping[str, Sequence[int]] | None], pl.LightningDataModule],
    out: str | Path,
    view_map: Mapping[str, str] | None = None,
    ks: Sequence[int] = (1, 3, 10),
    modes: Sequence[str] = FINETUNE_MODES,
    max_epochs: int = 4,
    patience: int = 2,
    lr: float = 1e-4,
    weight_decay: float = 0.01,
    seed: int = 0,
    accelerator: str = "auto",
) -> list[TransferRow]:
    """Measure ``source`` on new views zero-shot, fine-tuned on k of their trials per mode, and trained from scratch.

    Args:
        source: The trained task (eval mode), e.g. :func:`~dlfd_lightning.io.zoo.load_pretrained`'s.
        make_datamodule: The new views' data: as configured for None, else with the split it is given
            (``{"train": [...], "val": [...], "test": [...]}``; validation and test stay the configured ones).
        out: Folder of the rows, logs, checkpoints, table and plot.
        view_map: ``{new view: model view}`` (see :func:`map_views`); None: the data serves the model's views.
        ks: Numbers of training trials of the new views; the first k of a seeded permutation of the configured
            training trials (so the trials of a smaller k are among those of a larger one); empty: zero-shot
            only.
        modes: Fine-tune modes (:data:`FINETUNE_MODES`); empty: only scratch runs beside zero-shot.
        max_epochs: Epochs of every fine-tune and scratch run (the same budget for each).
        patience: Early stopping on the validation loss; the best epoch is scored.
        lr: AdamW's learning rate of the gradient-trained runs.
        weight_decay: AdamW's weight decay.
        seed: Seed of the trial draw and of every run.
        accelerator: Lightning's accelerator.

    Returns:
        The rows: the zero-shot two, then per k scratch and each mode, then the baselines (from the zero-shot run).

    Raises:
        CheckpointError: If the data does not fit the model (other window, image size, state, horizon, encoder)
            or its views are not mapped onto the model's.
        DatasetError: If a k exceeds the configured training trials.
        ValueError: For a mode the task cannot fine-tune in.
    """
    out = Path(out)
    (out / "rows").mkdir(parents=True, exist_ok=True)
    base = make_datamodule(None)
    data_spec: DataSpec = base.spec  # type: ignore[attr-defined]
    model_spec: DataSpec = source.spec
    other = model_spec.differences(data_spec, ignore=("views",))
    if other:
        listed = "; ".join(f"{name}: model {mine}, data {theirs}" for name, mine, theirs in other)
        raise CheckpointError(
            f"the data does not fit the model beyond its views ({listed}); configure it as the model was trained"
        )
    map_views(model_spec.views, data_spec.views, view_map)
    for mode in (modes or ["all"]) if ks else ():  # what the task cannot train in is refused before any run
        set_trainable(retarget(source, data_spec.views), mode)
    base.prepare_data()
    base.setup("fit")
    splits: dict[str, list[int]] = base.splits  # type: ignore[attr-defined]
    train = list(splits["train"])
    too_many = [k for k in ks if not 1 <= k <= len(train)]
    if too_many:
        raise DatasetError(f"--k {list(ks)}: each k must lie in [1, {len(train)}], the configured training trials")
    order = [int(t) for t in np.random.default_rng(seed).permutation(train)]
    _claim(out, _settings(source, base, view_map, ks, modes, (max_epochs, patience, lr, weight_decay, seed)))

    rows: list[TransferRow] = []

    def finished(row: TransferRow) -> TransferRow | None:
        path = out / "rows" / f"{row.key}.json"
        if path.is_file():
            log.info("%s (k=%d): done in an earlier run, kept (%s)", row.name, row.k, path)
            return TransferRow(**json.loads(path.read_text()))
        return None

    def keep(row: TransferRow) -> None:
        with atomic_path(out / "rows" / f"{row.key}.json") as tmp:
            tmp.write_text(json.dumps(dataclasses.asdict(row), indent=1))
        rows.append(row)

    for name, callbacks in ((ZERO_SHOT, []), (ZERO_SHOT_NEUTRAL, [NeutralCalibration()])):
        row = TransferRow(name)
        done = finished(row)
        if done is not None:
            rows.append(done)
            continue
        tic = time.perf_counter()
        pl.seed_everything(seed, verbose=False)
        task = retarget(source, data_spec.views)
        trainer = _trainer(out / row.key, accelerator, callbacks=callbacks)
        row.figures = _evaluate(task, base, trainer, None)
        row.seconds = time.perf_counter() - tic
        keep(row)

    for k in ks:
        trials = sorted(order[:k])
        for name in (SCRATCH, *(f"fine-tune {m}" for m in modes)):
            row = TransferRow(name, k, trials)
            done = finished(row)
            if done is not None:
                rows.append(done)
                continue
            log.info("transfer: %s on %d trial(s) %s of the new views", name, k, trials)
            tic = time.perf_counter()
            pl.seed_everything(seed, verbose=False)
            if name == SCRATCH:
                task = _fresh(source, data_spec.views)
                row.trainable = sum(p.numel() for p in task.parameters())
            else:
                task = retarget(source, data_spec.views)
                row.trainable = set_trainable(task, name.removeprefix("fine-tune "))
            task.optimizer = functools.partial(torch.optim.AdamW, lr=lr, weight_decay=weight_decay)
            datamodule = make_datamodule({**splits, "train": trials})
            trainer = _trainer(out / row.key, accelerator, max_epochs, patience)
            trainer.fit(task, datamodule=datamodule)
            row.figures = _evaluate(task, datamodule, trainer, "best")
            row.seconds = time.perf_counter() - tic
            keep(row)

    zero = rows[0].figures
    for baseline in BASELINES:
        figures = {
            key.replace(f"/{baseline}/", "/model/"): value for key, value in zero.items() if f"/{baseline}/" in key
        }
        rows.append(TransferRow(baseline, figures=figures))
    _write_outputs(rows, out, model_spec.horizon)
    return rows


SETTINGS_FILE: Final = "settings.json"
"""What a transfer folder's rows were measured with; a re-run with other settings is refused, not mixed in."""

# data settings that change how fast a run goes, not what it measures
_SPEED_ONLY: Final = ("num_workers", "cache_dir", "cache_workers")


def _settings(
    source: nn.Module, datamodule: pl.LightningDataModule, view_map: Mapping[str, str] | None,
    ks: Sequence[int], modes: Sequence[str], budget: tuple[Any, ...],
) -> dict[str, Any]:  # fmt: skip
    """The source's identity (its weights' sha256), the data's settings and the runs' budget, as plain data."""
    digest = hashlib.sha256()
    for name, tensor in sorted(source.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    # flat (see flatten_settings), as the folders of earlier releases recorded them
    data = {k: v for k, v in flatten_settings(datamodule.hparams).items() if k not in _SPEED_ONLY}
    return json.loads(json.dumps({
        "source": digest.hexdigest(), "data": data, "view_map": view_map, "ks": list(ks), "modes": list(modes),
        "max_epochs, patience, lr, weight_decay, seed": list(budget),
    }, default=str))  # fmt: skip


def _claim(out: Path, settings: dict[str, Any]) -> None:
    """Record ``settings`` in ``out``, or check that the rows already there were measured with them.

    A new k or mode adds rows to a folder; other data, another source or another budget do not.

    Raises:
        DatasetError: If ``out`` holds rows of other settings.
    """
    path = out / SETTINGS_FILE
    if path.is_file():
        earlier = json.loads(path.read_text())
        other = [key for key in settings if key not in ("ks", "modes") and earlier.get(key) != settings[key]]
        if other:
            raise DatasetError(
                f"{out} holds a transfer measured with other {', '.join(other)} (see {path}); give another --out or "
                "delete it"
            )
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(settings, indent=1))


def table_columns(horizon: int) -> list[tuple[str, str]]:
    """(header, figure key) of the table's error columns: mean position error at each reported step, val and test."""
    return [
        (f"{stage} mm @{s}", f"{stage}/model/{step_key('pos_mm', s)}")
        for stage in ("val", "test")
        for s in reported_steps(horizon)
    ]


def format_transfer_table(rows: Sequence[TransferRow], horizon: int) -> str:
    """The rows as a Markdown table: how each model was obtained, then its mean position error (mm) by step."""
    columns = table_columns(horizon)
    header = ["model", "k trials", "trained weights", *(c for c, _ in columns), "time s"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [row.name, str(row.k), f"{row.trainable:,}"]
        cells += [f"{row.figures[key]:.4g}" if key in row.figures else "-" for _, key in columns]
        cells.append(f"{row.seconds:.1f}" if row.seconds else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _write_outputs(rows: Sequence[TransferRow], out: Path, horizon: int) -> None:
    """``transfer.md`` (the table), ``transfer.csv`` (every figure) and ``transfer.png`` (error against k)."""
    from dlfd_lightning.evaluation.plots import plot_transfer

    table = format_transfer_table(rows, horizon)
    with atomic_path(out / "transfer.md") as tmp:
        tmp.write_text(table + "\n")
    keys = sorted({key for row in rows for key in row.figures})
    with atomic_path(out / "transfer.csv") as tmp, tmp.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["model", "k", "trials", "trainable", "seconds", *keys])
        for row in rows:
            trials = " ".join(map(str, row.trials))
            writer.writerow([row.name, row.k, trials, row.trainable, f"{row.seconds:.1f}",
                             *(row.figures.get(k, "") for k in keys)])  # fmt: skip
    steps = sorted({1, horizon})
    plot_transfer([(row.name, row.k, row.figures) for row in rows], out / "transfer.png", steps, title=out.name)
    log.info("transfer table (mean position error, mm):\n%s\nwrote %s", table, out)
