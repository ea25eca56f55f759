"""Training a bagging ensemble member by member, resumable, into one checkpoint.

``python -m dlfd_lightning fit`` runs :func:`train_ensemble` when the model is an
:class:`~dlfd_lightning.tasks.ensemble.EnsembleTask`. The run's folder holds one sub-folder per member::

    <default_root_dir>/ensemble/
        member_1/lightning_logs/version_0/checkpoints/{best, last}.ckpt   # the member's own Trainer
        member_1/member.ckpt      # written when member 1 has finished: its best weights
        ...
        ensemble.ckpt             # all members in one checkpoint, written at the end

A killed run, started again with the same command, loads every finished member from its ``member.ckpt``,
resumes the member it was on from that member's ``last.ckpt`` (Lightning's exact resume) and goes on.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import lightning.pytorch as pl

from dlfd_lightning.data.bagging import member_windows
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.io.checkpoints import read_checkpoint, write_task_checkpoint
from dlfd_lightning.tasks.ensemble import EnsembleTask

log = logging.getLogger(__name__)

MEMBER_DONE = "member.ckpt"
"""The file a finished member leaves in its folder: its best weights."""
ENSEMBLE_CKPT = "ensemble.ckpt"

TrainerFactory = Callable[[int, Path], pl.Trainer]
"""(member k, its folder) -> a fresh Trainer that writes under that folder (``default_root_dir``)."""


def train_ensemble(
    ensemble: EnsembleTask, datamodule: DLfDDataModule, make_trainer: TrainerFactory, folder: str | Path
) -> Path:
    """Train every member of ``ensemble`` on its bootstrap resample, one after another; write ``ensemble.ckpt``.

    Member k trains with a Trainer from ``make_trainer(k, folder / f"member_{k}")`` on the windows that
    :func:`~dlfd_lightning.data.bagging.member_windows` draws with its seed; its best checkpoint (else its last
    weights) becomes its weights. Every member shares the ensemble's normalisation statistics (all training
    trials); validation runs on the whole validation split.

    Args:
        ensemble: the untrained (or partly trained) ensemble.
        datamodule: the data; its training windows are resampled per member and restored at the end.
        make_trainer: the factory of each member's Trainer.
        folder: where the members' folders and the ensemble's checkpoint go.

    Returns:
        The path of the ensemble's checkpoint.
    """
    root = Path(folder)
    root.mkdir(parents=True, exist_ok=True)
    datamodule.prepare_data()
    datamodule.setup("fit")
    if not bool(ensemble.normalizer.fitted):
        ensemble.normalizer.load_stats(datamodule.statistics(ensemble.residual_to))
    ensemble.share_statistics()
    window_trials = datamodule.train_window_trials()
    count = len(ensemble.members)
    try:
        for k in range(1, count + 1):
            member = ensemble.member(k)
            member_dir = root / f"member_{k}"
            done = member_dir / MEMBER_DONE
            if done.is_file():
                member.load_state_dict(read_checkpoint(done, f"member {k}")["state_dict"])
                log.info("member %d/%d: finished before, weights from %s", k, count, done)
                continue
            indices = member_windows(
                window_trials, ensemble.member_bootstrap(k), ensemble.member_seed(k), ensemble.member_recency()
            )
            datamodule.resample_training(indices)
            drawn = sorted({int(t) for t in window_trials[indices]})
            log.info(
                "member %d/%d: %d training windows from trials %s (seed %d)",
                k, count, len(indices), drawn, ensemble.member_seed(k),
            )  # fmt: skip
            resume = _last_checkpoint(member_dir)
            if resume is not None:
                log.info("member %d/%d: resuming from %s", k, count, resume)
            pl.seed_everything(ensemble.member_seed(k), workers=True)  # the member's shuffling and dropout
            trainer = make_trainer(k, member_dir)
            trainer.fit(member, datamodule=datamodule, ckpt_path=str(resume) if resume else None)
            best = getattr(trainer.checkpoint_callback, "best_model_path", "") if trainer.checkpoint_callback else ""
            if best:
                member.load_state_dict(read_checkpoint(best, f"member {k} best checkpoint")["state_dict"])
            write_task_checkpoint(member, done)
    finally:
        datamodule.resample_training(None)
    ensemble.share_statistics()
    return write_task_checkpoint(ensemble, root / ENSEMBLE_CKPT)


def _last_checkpoint(member_dir: Path) -> Path | None:
    """The newest ``last.ckpt`` a member's earlier, interrupted Trainer left (None if it left none)."""
    found = sorted(member_dir.glob("**/checkpoints/last*.ckpt"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None
