"""Which windows each process sees, in which order: samplers and loaders that make runs repeatable and resumable.

Three promises, each kept here once:

- **One process or several, the same evaluation.** Validation, test and predict loaders shard their windows
  over the processes without padding (:class:`~lightning.pytorch.overrides.distributed.UnrepeatedDistributedSampler`):
  Lightning's default sampler would repeat windows to even the shards out, so the metrics of ``--trainer.devices 2``
  would count some windows twice. Every window is scored exactly once; the torchmetrics states then sum across
  processes.
- **The order is a function of the seed and the epoch.** The training order of epoch ``e`` is the
  permutation that :class:`~torch.utils.data.DistributedSampler` draws from ``seed + e`` (one process:
  the whole permutation; several: every ``world_size``-th window of it), never a draw from the global random
  state, which model construction and checkpoint loading consume differently in a resumed run.
- **A checkpoint knows where in the epoch it was taken.** :class:`ResumableLoader` implements Lightning's
  ``state_dict`` / ``load_state_dict`` loader protocol: a checkpoint written mid-epoch records the batches the
  training loop had processed; a run resumed from it skips those batches of the same permutation. Epoch-end
  checkpoints need no state: the next epoch's order follows from the seed. The random state that
  augmentation and dropout draw from is reseeded at every training batch from (seed, epoch, batch, rank)
  (:func:`seed_batch`), so a resumed run draws what the unbroken one drew, on every process and device.

The seed is Lightning's: ``seed_everything`` (the configs' ``seed_everything: 0``) exports it as
``PL_GLOBAL_SEED``, which Lightning's own distributed sampler also reads; without it the seed is 0.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sized
from typing import Any

import numpy as np
import torch
from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler
from torch.utils.data import DataLoader, Dataset, DistributedSampler

__all__ = ["EpochSampler", "ResumableLoader", "evaluation_sampler", "global_seed", "seed_batch"]

SEED_VARIABLE = "PL_GLOBAL_SEED"
"""The environment variable ``lightning.seed_everything`` sets; its value seeds the order and the epochs."""


def global_seed() -> int | None:
    """The run's seed from ``seed_everything`` (``PL_GLOBAL_SEED``), or None for an unseeded run."""
    value = os.environ.get(SEED_VARIABLE)
    return int(value) if value is not None else None


def batch_seed(seed: int, epoch: int, batch: int, rank: int) -> int:
    """A 63-bit seed of its own for every (run seed, epoch, batch, process): no two of them share a stream."""
    state = np.random.SeedSequence([seed, epoch, batch, rank]).generate_state(2, dtype=np.uint64)
    return int(state[0] >> np.uint64(1))


def seed_batch(epoch: int, batch: int, rank: int) -> None:
    """Reseed torch's random state (CPU and every GPU) for training batch ``batch`` of ``epoch`` on ``rank``.

    Seeded runs only (an unseeded run is left alone). The augmentations and dropout of a batch then draw the
    same numbers whether the run got there without a break or was resumed from any checkpoint, on any
    number of processes: no random state has to be saved or restored.
    """
    seed = global_seed()
    if seed is not None:
        torch.manual_seed(batch_seed(seed, epoch, batch, rank))


class EpochSampler(DistributedSampler):  # type: ignore[type-arg]
    """The training order: epoch ``e``'s permutation drawn from ``seed + e``, this process's share of it.

    A :class:`~torch.utils.data.DistributedSampler` (Lightning calls its ``set_epoch`` at every epoch and
    leaves it in place under DDP) that can be told to skip the first windows of one epoch, for a run resumed
    from a checkpoint taken inside that epoch.

    Args:
        dataset: the training windows.
        num_replicas: processes (the trainer's world size).
        rank: this process's global rank.
        seed: the run's seed.
    """

    def __init__(self, dataset: Dataset[Any], num_replicas: int = 1, rank: int = 0, seed: int = 0) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed, drop_last=False)
        self._skip: tuple[int, int] | None = None  # (epoch, windows of it to skip), once

    def resume(self, epoch: int, skip: int) -> None:
        """Skip the first ``skip`` windows of this process's share when epoch ``epoch`` is iterated next."""
        self._skip = (epoch, skip)

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())
        if self._skip is not None:
            epoch, skip = self._skip
            self._skip = None
            if epoch == self.epoch:  # a resume from the end of an epoch starts the next one whole
                indices = indices[skip:]
        return iter(indices)


def evaluation_sampler(dataset: Dataset[Any], num_replicas: int, rank: int) -> UnrepeatedDistributedSampler | None:
    """This process's share of evaluation windows, each window on exactly one process; None for one process."""
    if num_replicas <= 1:
        return None
    if not isinstance(dataset, Sized) or len(dataset) < num_replicas:
        # a process without a batch would wait forever for the others' first collective
        size = len(dataset) if isinstance(dataset, Sized) else "?"
        raise ValueError(
            f"{size} evaluation windows cannot be shared by {num_replicas} processes (each needs one); use fewer "
            "devices or more validation/test trials"
        )
    return UnrepeatedDistributedSampler(dataset, num_replicas=num_replicas, rank=rank, shuffle=False)


class ResumableLoader(DataLoader):  # type: ignore[type-arg]
    """The training DataLoader, whose position inside an epoch a Lightning checkpoint records.

    Lightning saves ``state_dict()`` with every checkpoint and calls ``load_state_dict`` when a run restarts
    inside an epoch (not after a finished one), before it creates the epoch's iterator (whose worker
    processes read the sampler at once). The position is the number of batches the training loop had
    processed (``processed``, read at save time: what it has stepped on, not what the loader has prefetched).

    Args:
        dataset: the training windows.
        sampler: their :class:`EpochSampler`.
        processed: returns the batches of the current epoch the training loop has processed.
        **kwargs: the other :class:`~torch.utils.data.DataLoader` arguments (not ``shuffle``).
    """

    def __init__(
        self, dataset: Dataset[Any], sampler: EpochSampler, processed: Callable[[], int], **kwargs: Any
    ) -> None:
        super().__init__(dataset, sampler=sampler, **kwargs)
        self._epoch_sampler = sampler
        self._processed = processed

    def state_dict(self) -> dict[str, Any]:
        """The epoch, the batches of it processed, and what decides their windows (batch size, processes)."""
        sampler = self._epoch_sampler
        return {
            "epoch": int(sampler.epoch),
            "batches": int(self._processed()),
            "batch_size": int(self.batch_size or 1),
            "num_replicas": int(sampler.num_replicas),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resume inside epoch ``state["epoch"]`` after its processed batches.

        Raises:
            ValueError: If the batch size or the number of processes differs from the checkpoint's: the
                batches done would be other windows.
        """
        sampler = self._epoch_sampler
        mine = {"batch_size": int(self.batch_size or 1), "num_replicas": int(sampler.num_replicas)}
        theirs = {k: int(state.get(k, v)) for k, v in mine.items()}
        if mine != theirs:
            raise ValueError(
                f"the checkpoint was taken inside an epoch with {theirs}, this run has {mine}; resume with the "
                "same batch size and devices, or from an end-of-epoch checkpoint"
            )
        sampler.set_epoch(int(state["epoch"]))
        sampler.resume(int(state["epoch"]), int(state["batches"]) * mine["batch_size"])
