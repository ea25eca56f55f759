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

from dlfd_lightning.apps.runs import claim, read_row, write_row
from dlfd_lightning.apps.transfer.retarget import FINETUNE_MODES, fresh, map_views, retarget, set_trainable
from dlfd_lightning.apps.transfer.table import TransferRow, format_transfer_table, write_outputs
from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError, DatasetError
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.datamodules.settings import flatten_settings
from dlfd_lightning.evaluation.baselines import BASELINES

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

ZERO_SHOT: Final = "zero-shot"
ZERO_SHOT_NEUTRAL: Final = "zero-shot, neutral calibration"
SCRATCH: Final = "scratch"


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
    _check_fit(source, data_spec, view_map, ks, modes)
    base.prepare_data()
    base.setup("fit")
    splits: dict[str, list[int]] = base.splits  # type: ignore[attr-defined]
    order = _trial_order(splits["train"], ks, seed)
    settings = _settings(source, base, view_map, ks, modes, (max_epochs, patience, lr, weight_decay, seed))
    claim(out, SETTINGS_FILE, settings, "a transfer", grows=("ks", "modes"))  # a new k or mode adds rows
    runs = _Runs(source, data_spec.views, out, accelerator, seed, max_epochs, patience, lr, weight_decay)
    rows = runs.rows(base, make_datamodule, splits, order, ks, modes)
    rows += _baseline_rows(rows[0].figures)
    write_outputs(rows, out, source.spec.horizon)
    return rows


def _check_fit(
    source: Any, data_spec: DataSpec, view_map: Mapping[str, str] | None, ks: Sequence[int], modes: Sequence[str]
) -> None:
    """Refuse, before any run, data that does not fit the model, unmapped views and modes the task cannot train in.

    Raises:
        CheckpointError: If the data differs from the model beyond its views, or its views are not mapped.
        ValueError: For a mode the task cannot fine-tune in.
    """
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


def _trial_order(train: Sequence[int], ks: Sequence[int], seed: int) -> list[int]:
    """The configured training trials in a seeded order: the first k of it are a row's k trials.

    Raises:
        DatasetError: If a k exceeds the training trials.
    """
    train = list(train)
    too_many = [k for k in ks if not 1 <= k <= len(train)]
    if too_many:
        raise DatasetError(f"--k {list(ks)}: each k must lie in [1, {len(train)}], the configured training trials")
    return [int(t) for t in np.random.default_rng(seed).permutation(train)]


def _kept_or_run(out: Path, row: TransferRow, run: Callable[[TransferRow], None]) -> TransferRow:
    """``row`` as an earlier run kept it in ``<out>/rows``; else measured by ``run``, timed and kept."""
    record = read_row(out, row.key)
    if record is not None:
        log.info("%s (k=%d): done in an earlier run, kept (%s)", row.name, row.k, out / "rows" / f"{row.key}.json")
        return TransferRow(**record)
    tic = time.perf_counter()
    run(row)
    row.seconds = time.perf_counter() - tic
    write_row(out, row.key, dataclasses.asdict(row))
    return row


def _baseline_rows(zero: Mapping[str, float]) -> list[TransferRow]:
    """The baselines' rows, from the zero-shot run's figures (each scored on the same windows as the model)."""
    rows = []
    for baseline in BASELINES:
        figures = {
            key.replace(f"/{baseline}/", "/model/"): value for key, value in zero.items() if f"/{baseline}/" in key
        }
        rows.append(TransferRow(baseline, figures=figures))
    return rows


@dataclasses.dataclass(frozen=True)
class _Runs:
    """How every row of one transfer is run: the source, the new views, where it logs, the budget."""

    source: Any
    views: Sequence[str]
    out: Path
    accelerator: str
    seed: int
    max_epochs: int
    patience: int
    lr: float
    weight_decay: float

    def rows(
        self,
        base: pl.LightningDataModule,
        make_datamodule: Callable[[Mapping[str, Sequence[int]] | None], pl.LightningDataModule],
        splits: Mapping[str, Sequence[int]],
        order: Sequence[int],
        ks: Sequence[int],
        modes: Sequence[str],
    ) -> list[TransferRow]:
        """The zero-shot two on ``base``, then per k scratch and each mode on the first k trials of ``order``."""
        rows: list[TransferRow] = []
        for name, callbacks in ((ZERO_SHOT, []), (ZERO_SHOT_NEUTRAL, [NeutralCalibration()])):
            rows.append(_kept_or_run(self.out, TransferRow(name), functools.partial(self.zero_shot, base, callbacks)))
        for k in ks:
            trials = sorted(order[:k])
            # built inside each run, after its seeded task is drawn, as a run always drew them
            data = functools.partial(make_datamodule, {**splits, "train": trials})
            for name in (SCRATCH, *(f"fine-tune {m}" for m in modes)):
                row = TransferRow(name, k, trials)
                rows.append(_kept_or_run(self.out, row, functools.partial(self.trained, data)))
        return rows

    def zero_shot(self, datamodule: pl.LightningDataModule, callbacks: Sequence[pl.Callback], row: TransferRow) -> None:
        """Score the source as it is on the new views (``callbacks`` may change the batches): ``row``'s figures."""
        pl.seed_everything(self.seed, verbose=False)
        task = retarget(self.source, self.views)
        trainer = _trainer(self.out / row.key, self.accelerator, callbacks=callbacks)
        row.figures = _evaluate(task, datamodule, trainer, None)

    def trained(self, make_datamodule: Callable[[], pl.LightningDataModule], row: TransferRow) -> None:
        """Train ``row``'s model (scratch, or the source fine-tuned in a mode) on its k trials; score its best epoch."""
        log.info("transfer: %s on %d trial(s) %s of the new views", row.name, row.k, row.trials)
        pl.seed_everything(self.seed, verbose=False)
        if row.name == SCRATCH:
            task = fresh(self.source, self.views)
            row.trainable = sum(p.numel() for p in task.parameters())
        else:
            task = retarget(self.source, self.views)
            row.trainable = set_trainable(task, row.name.removeprefix("fine-tune "))
        task.optimizer = functools.partial(torch.optim.AdamW, lr=self.lr, weight_decay=self.weight_decay)
        datamodule = make_datamodule()
        trainer = _trainer(self.out / row.key, self.accelerator, self.max_epochs, self.patience)
        trainer.fit(task, datamodule=datamodule)
        row.figures = _evaluate(task, datamodule, trainer, "best")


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
