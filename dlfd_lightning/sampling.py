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
  training loop had processed and the global random state (augmentation and dropout draw from it); a run resumed
  from it skips those batches of the same permutation and restores the random state, so it trains on exactly
  what the uninterrupted run would have. Epoch-end checkpoints need no state: the next epoch's order follows
  from the seed, and :func:`seed_epoch` reseeds the random state at every epoch's start.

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

__all__ = ["EpochSampler", "ResumableLoader", "evaluation_sampler", "global_seed", "seed_epoch"]

SEED_VARIABLE = "PL_GLOBAL_SEED"
"""The environment variable ``lightning.seed_everything`` sets; its value seeds the order and the epochs."""


def global_seed() -> int | None:
    """The run's seed from ``seed_everything`` (``PL_GLOBAL_SEED``), or None for an unseeded run."""
    value = os.environ.get(SEED_VARIABLE)
    return int(value) if value is not None else None


def epoch_seed(seed: int, epoch: int, rank: int) -> int:
    """A 63-bit seed of its own for every (run seed, epoch, process): no two epochs or ranks share a stream."""
    return int(np.random.SeedSequence([seed, epoch, rank]).generate_state(2, dtype=np.uint64)[0] >> np.uint64(1))


def seed_epoch(epoch: int, rank: int) -> None:
    """Reseed torch's global random state for training epoch ``epoch`` on process ``rank`` (seeded runs only).

    The augmentations and dropout of an epoch then draw the same numbers whether the run got there without a
    break or was resumed from the previous epoch's checkpoint (which would otherwise start the epoch from the
    random state that loading left behind). An unseeded run is left alone.
    """
    seed = global_seed()
    if seed is not None:
        torch.manual_seed(epoch_seed(seed, epoch, rank))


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
    inside an epoch (not after a finished one). The position is the number of batches the training loop had
    processed (``processed``, read at save time: what it has stepped on, not what the loader has prefetched);
    the global random state goes with it.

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
        """The epoch, the batches of it processed, and the global random state (CPU)."""
        return {
            "epoch": int(self._epoch_sampler.epoch),
            "batches": int(self._processed()),
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Resume inside epoch ``state["epoch"]`` after its processed batches, with its random state."""
        batch_size = self.batch_size or 1
        self._epoch_sampler.resume(int(state["epoch"]), int(state["batches"]) * batch_size)
        torch.set_rng_state(state["torch_rng"])
