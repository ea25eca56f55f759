"""Training throughput of the F-CNN inside Lightning's Trainer against a hand-written PyTorch loop.

Both sides train the same model (CNNRegressionTask with the F-CNN of configs/dlfd/fcnn.yaml, from the same
initial weights) with the same optimiser (the task's configure_optimizers: Adam, lr 1e-3) on the same batches:
windows read once from the frame cache into memory and served by one DataLoader, so loading costs neither side
anything and the difference is the Trainer's own work (hooks, self.log, the optimiser-step closure, progress
tracking). The loop computes the loss exactly as the task's training step does. Each side trains --epochs
epochs over the batches (the first one warms up); the sides take turns --repeat times and the fastest epoch of
each counts. Goal: Lightning / hand-written >= 0.9 in windows/s.

    python benchmarks/lightning_overhead.py --root ../shared/d-lfd --trials 1-6

Without a d-lfd folder at --root a small synthetic dataset is written to a temporary folder first.
Time on a quiet machine: with other processes on the cores, torch's --threads oversubscribe them and
small operations slow down many-fold (--threads 1 then gives more stable, if lower, numbers).
"""

from __future__ import annotations

import argparse
import copy
import logging
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import torch
from _common import EpochTimer, add_window_arguments, bare_trainer, dataset_root
from torch import Tensor
from torch.utils.data import DataLoader

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.data.dlfd.reader import read_calibration, read_trial
from dlfd_lightning.data.frames import FrameCache, FrameSpec, VideoJob
from dlfd_lightning.data.state import robot_state
from dlfd_lightning.data.stats import fit_stats
from dlfd_lightning.data.windows import TrialSequence, WindowDataset, collate_windows
from dlfd_lightning.tasks.regression import CNNRegressionTask
from dlfd_lightning.tasks.settings import EncoderSettings


def lightning_epochs(model: CNNRegressionTask, loader: DataLoader, epochs: int) -> list[float]:  # type: ignore[type-arg]
    """Epoch times of ``Trainer.fit`` with everything off that the loop below does not do either."""
    timer = EpochTimer()
    trainer = bare_trainer(epochs, timer)
    trainer.fit(model, train_dataloaders=loader)
    return timer.seconds


def loop_epochs(model: CNNRegressionTask, loader: DataLoader, epochs: int) -> list[float]:  # type: ignore[type-arg]
    """Epoch times of the hand-written loop: the task's loss, zero_grad, backward, step."""
    optimizer = model.configure_optimizers()
    model.train()
    seconds = []
    for _ in range(epochs):
        start = time.perf_counter()
        for batch in loader:
            output = model(batch)  # (B, 7)
            loss = model.loss_fn(output, model.normalizer.target(batch[K.CURRENT_POSE], batch[K.NEXT_POSE]))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        seconds.append(time.perf_counter() - start)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_window_arguments(parser, window=2)
    parser.add_argument("--batches", type=int, default=20, help="batches per epoch, held in memory")
    parser.add_argument("--epochs", type=int, default=3, help="epochs per side and round (the first warms up)")
    # one round is noisy on 2 cores (0.86-1.13 seen for the same code): the fastest of three is the figure
    parser.add_argument("--repeat", type=int, default=3, help="rounds in which the sides take turns")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    # no banners or advice per fit: the loader is in memory on purpose, and the model runs on the CPU
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", ".*does not have many workers.*")
    warnings.filterwarnings("ignore", ".*GPU available but not used.*")
    warnings.filterwarnings("ignore", ".*but have no `val_dataloader`.*")
    warnings.filterwarnings("ignore", ".*isinstance.treespec, LeafSpec.*")  # inside Lightning, not ours
    size = (int(args.size[0]), int(args.size[1]))

    with tempfile.TemporaryDirectory(prefix="lightning-overhead-") as tmp:
        root = dataset_root(args.root, args.trials, args.views, Path(tmp))
        frames = FrameCache(Path(tmp) / "frames", FrameSpec(image_size=size), workers=0, progress=False)
        sequences = []
        for number in args.trials:
            trial = read_trial(root, number, args.views)
            jobs = [VideoJob(trial.videos[v], tuple(int(i) for i in trial.frame_index)) for v in args.views]
            frames.build(jobs)
            frame_arrays = [frames.open(job) for job in jobs]  # V x (T, C, H, W) uint8
            sequences.append(TrialSequence(number, robot_state(trial), trial.arm2_pose, trial.arm2_next, frame_arrays))
        calibration = read_calibration(root, args.views)  # (V, 24)
        dataset = WindowDataset(sequences, calibration, window=args.window)
        order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0)).tolist()
        # copied out of the memory maps: both sides then read the very same tensors from memory
        batches: list[dict[str, Tensor]] = [
            {k: v.clone() for k, v in dataset.__getitems__(order[i : i + args.batch]).items()}
            for i in range(0, min(len(order), args.batches * args.batch) - args.batch + 1, args.batch)
        ]
        stats = fit_stats(sequences, calibration)
    if not batches:
        parser.error(f"{len(dataset)} windows make no full batch of {args.batch}; give more --trials")
    loader: DataLoader[Any] = DataLoader(batches, batch_size=None, shuffle=False, collate_fn=collate_windows)

    torch.manual_seed(0)
    model = CNNRegressionTask(
        encoder=EncoderSettings(backbone="fcnn", kwargs={"widths": args.widths}),
        spec=DataSpec(views=tuple(args.views), window=args.window, image_size=size),
    )
    model.normalizer.load_stats(stats)
    best = {"hand-written loop": float("inf"), "Lightning Trainer": float("inf")}
    for _ in range(args.repeat):
        # the sides take turns, so a burst of load from elsewhere hits both alike; the fastest epoch counts
        for name, run in (("hand-written loop", loop_epochs), ("Lightning Trainer", lightning_epochs)):
            seconds = run(copy.deepcopy(model), loader, args.epochs)  # the same initial weights every time
            best[name] = min(best[name], *(seconds[1:] or seconds))  # the first epoch warms up

    windows = len(batches) * args.batch
    print(
        f"{len(batches)} batches of {args.batch} windows ({len(args.trials)} trials, window {args.window}, "
        f"{len(args.views)} views, {size[0]}x{size[1]}); F-CNN widths {args.widths}; torch threads: {args.threads}; "
        f"fastest of {args.repeat} x {max(args.epochs - 1, 1)} epochs"
    )
    rates = {name: windows / seconds for name, seconds in best.items()}
    for name, rate in rates.items():
        print(f"{name + ':':19s} {best[name]:7.2f} s an epoch ({rate:,.1f} windows/s)")
    ratio = rates["Lightning Trainer"] / rates["hand-written loop"]
    print(f"ratio Lightning / hand-written: {ratio:.3f} (goal >= 0.9)")


if __name__ == "__main__":
    main()
