"""Training epoch time of KF-RMLP (one EKF update per batch) against a GRU head trained by Adam.

Both models read the same batches of feature windows: ``(B, N, V, F)`` features with state, calibration and
poses, random and held in memory, so the measurement is the models' and optimisers' cost, not the feature
cache's (a real cache serves windows of the same shapes; the values do not change the cost). The GRU is
:class:`~dlfd_lightning.tasks.sequence.RecurrentTask` with the released head (GRU 150 -> 100, dense 50 -> 40,
Adam); the KF-RMLP is :class:`~dlfd_lightning.tasks.kf_rmlp.KFRMLPTask` (20 self-recurrent neurons, global EKF by
default), whose frozen fusion is here the GRU task's initial one (in a real run it is the encoder's). Each runs
``--epochs`` epochs under a Lightning Trainer without validation, logging or checkpoints; the first epoch is a
warm-up and the median of the others is reported, with the ratio KF-RMLP / GRU.

    python benchmarks/kf_rmlp_vs_gru.py --windows 1600 --window 10 --batch 32 --epochs 4
    python benchmarks/kf_rmlp_vs_gru.py --mode neuron  # node-decoupled EKF
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import statistics
import warnings
from typing import Any

import lightning.pytorch as pl
import torch
from _common import EpochTimer, bare_trainer
from torch import Tensor
from torch.utils.data import DataLoader

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.tasks.kf_rmlp import KFRMLPTask
from dlfd_lightning.tasks.sequence import RecurrentTask
from dlfd_lightning.tasks.settings import KF_FILTER


def feature_batches(windows: int, batch: int, window: int, views: int, features: int) -> list[dict[str, Tensor]]:
    """Collated batches of random feature windows, as DLfDDataModule(encoder_ckpt=...) serves them."""
    g = torch.Generator().manual_seed(0)
    out = []
    for start in range(0, windows, batch):
        b = min(batch, windows - start)
        current = torch.randn(b, 7, generator=g, dtype=torch.float64)
        pad = torch.zeros(b, window, dtype=torch.bool)
        pad[: b // 4, : window // 2] = True  # some windows start before their trial, as real ones do
        out.append(
            {
                K.IMAGES: torch.rand(b, window, views, features, generator=g),  # (B, N, V, F)
                K.STATE: torch.randn(b, window, 13, generator=g),  # (B, N, D)
                K.CALIBRATION: torch.randn(b, views, 24, generator=g),  # (B, V, C)
                K.PAD_MASK: pad,  # (B, N)
                K.CURRENT_POSE: current,  # (B, 7)
                K.PREVIOUS_POSE: current,
                K.NEXT_POSE: current + 0.01 * torch.randn(b, 7, generator=g, dtype=torch.float64),
                K.TRIAL: torch.zeros(b, dtype=torch.long),
                K.TIME: torch.arange(start, start + b),
            }
        )
    return out


def epoch_seconds(model: pl.LightningModule, batches: list[dict[str, Tensor]], epochs: int) -> float:
    """Median training epoch time after a warm-up epoch."""
    timer = EpochTimer()
    trainer = bare_trainer(epochs, timer)
    loader: DataLoader[Any] = DataLoader(batches, batch_size=None)  # type: ignore[arg-type]  # pre-collated dicts
    trainer.fit(model, train_dataloaders=loader)
    return statistics.median(timer.seconds[1:] or timer.seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--windows", type=int, default=1600, help="training windows per epoch")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--window", type=int, default=10, help="steps N per window")
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--features", type=int, default=768, help="features F per view (quickstart F-CNN: 768)")
    parser.add_argument("--epochs", type=int, default=4, help="epochs per model, the first one a warm-up")
    parser.add_argument("--mode", default="global", choices=["global", "group", "layer", "neuron"])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    logging.getLogger("lightning").setLevel(logging.WARNING)
    logging.getLogger("lightning.pytorch").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=".*does not have many workers.*")
    warnings.filterwarnings("ignore", message=".*isinstance.treespec, LeafSpec.*")

    batches = feature_batches(args.windows, args.batch, args.window, args.views, args.features)
    views = tuple(f"p{1 + i // 2}_{('left', 'right')[i % 2]}" for i in range(args.views))
    spec = DataSpec(views=views, window=args.window, feature_dim=args.features, encoder_hash="benchmark")
    pl.seed_everything(0, verbose=False)
    gru = RecurrentTask(head="gru", hidden=(150, 100), dense=(50, 40), spec=spec)
    kf = KFRMLPTask(hidden_sizes=(20,), filter=dataclasses.replace(KF_FILTER, mode=args.mode), spec=spec)
    kf.fusion.load_state_dict(gru.fusion.state_dict())  # any fixed fusion costs the same
    kf.fusion_loaded.fill_(True)
    n = kf.configure_optimizers().num_weights

    gru_s = epoch_seconds(gru, batches, args.epochs)
    kf_s = epoch_seconds(kf, batches, args.epochs)
    print(
        f"{args.windows} feature windows of N={args.window} x V={args.views} x F={args.features}, batch {args.batch} "
        f"({len(batches)} updates/epoch), {args.threads} threads; median of {max(args.epochs - 1, 1)} epochs "
        "after a warm-up"
    )
    print(f"GRU 150-100 + dense 50-40, Adam:           {gru_s:8.3f} s/epoch")
    print(
        f"KF-RMLP 20 neurons, {args.mode} EKF n={n}, M={7 * args.batch}: {kf_s:8.3f} s/epoch "
        f"({kf_s / len(batches) * 1e3:.1f} ms/update)"
    )
    print(f"ratio KF-RMLP / GRU:                        {kf_s / gru_s:8.2f}")


if __name__ == "__main__":
    main()
