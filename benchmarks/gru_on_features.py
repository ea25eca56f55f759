"""Epoch time of a GRU head on cached features against the same head fed through the frozen CNN.

(a) features: the head (RecurrentTask, two GRU layers of 150 and 100 units, dense 50 -> 40 -> 7) trains on
    windows of per-frame features read from the feature cache, as the second stage of two-stage training does;
(b) frames: the same head, windows, batch order and optimiser (Adam, lr 1e-3), but every window's frames
    go through the frozen F-CNN (eval mode, no gradients) at every step, as training without the cache would.
Both are the same plain PyTorch loop (no Lightning, so only the input path differs), each from the same
initial weights after an untimed warm-up of two batches; with --repeat the paths take turns and the fastest
epoch of each counts. The one-off encoding of every frame into the
feature cache is timed apart; the encoder is a freshly initialised F-CNN (the timing does not depend on its
weights). Goal: (b) / (a) >= 20 per epoch.

    python benchmarks/gru_on_features.py --root ../shared/d-lfd --trials 1-6

Without a d-lfd folder at --root a small synthetic dataset is written to a temporary folder first.
Time on a quiet machine: with other processes on the cores, torch's --threads oversubscribe them and
small operations slow down many-fold (--threads 1 then gives more stable, if lower, numbers).
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from _common import add_window_arguments, dataset_root
from torch import Tensor
from torch.utils.data import DataLoader

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.data.dlfd.reader import read_calibration, read_trial
from dlfd_lightning.data.features import FeatureCache, FeatureJob
from dlfd_lightning.data.frames import FrameCache, FrameSpec, VideoJob
from dlfd_lightning.data.state import robot_state
from dlfd_lightning.data.stats import fit_stats
from dlfd_lightning.data.windows import TrialSequence, WindowDataset, collate_windows
from dlfd_lightning.io.encoders import encoder_hash
from dlfd_lightning.models.encoder import FrozenEncoder
from dlfd_lightning.tasks.regression import CNNRegressionTask
from dlfd_lightning.tasks.sequence import RecurrentTask
from dlfd_lightning.tasks.settings import EncoderSettings

WARMUP_BATCHES = 2


def train_epoch(
    head: RecurrentTask,
    loader: DataLoader,  # type: ignore[type-arg]
    encode: Callable[[Tensor], Tensor] | None,
    limit: int | None,
) -> tuple[float, int]:
    """One epoch (at most ``limit`` batches) of the head; returns (seconds, windows)."""
    optimizer = head.configure_optimizers()
    head.train()
    windows, start = 0, time.perf_counter()
    for i, batch in enumerate(loader):
        if limit is not None and i == limit:
            break
        if encode is not None:
            with torch.no_grad():  # no_grad, not inference_mode: the head's autograd keeps these features
                batch[K.IMAGES] = encode(batch[K.IMAGES])  # (B, N, V, C, H, W) uint8 -> (B, N, V, F)
        output = head(batch)  # (B, 7)
        loss = head.loss_fn(output, head.normalizer.target(batch[K.CURRENT_POSE], batch[K.NEXT_POSE]))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        windows += len(output)
    return time.perf_counter() - start, windows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_window_arguments(parser, window=10)
    parser.add_argument("--batches", type=int, default=None, help="batches per epoch (default: the whole epoch)")
    parser.add_argument("--repeat", type=int, default=1, help="timed epochs of each path; the fastest counts")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache-dir", type=Path, default=None, help="reuse a cache folder (default: a fresh one)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    size = (int(args.size[0]), int(args.size[1]))

    with tempfile.TemporaryDirectory(prefix="gru-on-features-") as tmp:
        root = dataset_root(args.root, args.trials, args.views, Path(tmp))
        cache_dir = args.cache_dir or Path(tmp) / "cache"
        frames = FrameCache(cache_dir / "frames", FrameSpec(image_size=size), workers=0, progress=False)
        cnn = CNNRegressionTask(
            encoder=EncoderSettings(backbone="fcnn", kwargs={"widths": args.widths}),
            spec=DataSpec(views=tuple(args.views), window=args.window, image_size=size),
        )
        encode = FrozenEncoder(cnn.encoder, args.views, encoder_hash(cnn), device="cpu")
        features = FeatureCache(
            cache_dir / "features", frames, encode, encode.identity, encode.feature_dim, progress=False
        )
        trials = [read_trial(root, n, args.views) for n in args.trials]
        jobs = {
            t.number: [VideoJob(t.videos[v], tuple(int(i) for i in t.frame_index)) for v in args.views] for t in trials
        }
        feature_jobs = {
            n: [FeatureJob(job, v) for job, v in zip(js, args.views, strict=True)] for n, js in jobs.items()
        }
        frames.build([job for per_trial in jobs.values() for job in per_trial])
        start = time.perf_counter()
        features.build([job for per_trial in feature_jobs.values() for job in per_trial])
        encode_s = time.perf_counter() - start

        def sequences(source: str) -> list[TrialSequence]:
            return [
                TrialSequence(
                    t.number,
                    robot_state(t),
                    t.arm2_pose,
                    t.arm2_next,
                    [frames.open(j) for j in jobs[t.number]]
                    if source == "frames"
                    else [features.open(j) for j in feature_jobs[t.number]],  # V x (T, F) float32
                )
                for t in trials
            ]

        calibration = read_calibration(root, args.views)  # (V, 24)
        frame_seqs, feature_seqs = sequences("frames"), sequences("features")
        head = RecurrentTask(
            head="gru",
            hidden=(150, 100),
            dense=(50, 40),
            spec=DataSpec(
                views=tuple(args.views),
                window=args.window,
                image_size=size,
                feature_dim=features.feature_dim,
                encoder_hash=features.identity,
            ),
        )
        head.normalizer.load_stats(fit_stats(frame_seqs, calibration))
        encoder = cnn.encoder.eval().requires_grad_(False)
        views, dim = len(args.views), features.feature_dim

        def through_cnn(images: Tensor) -> Tensor:
            b, n = images.shape[:2]
            return encoder(images).reshape(b, n, views, dim)  # (B, N, V*F) -> (B, N, V, F)

        def loader(seqs: list[TrialSequence]) -> DataLoader:  # type: ignore[type-arg]
            # the same seed gives both paths the same batches in the same order
            return DataLoader(
                WindowDataset(seqs, calibration, window=args.window),
                batch_size=args.batch,
                shuffle=True,
                generator=torch.Generator().manual_seed(0),
                collate_fn=collate_windows,
            )

        paths = {"features": (feature_seqs, None), "frames": (frame_seqs, through_cnn)}
        best = dict.fromkeys(paths, float("inf"))
        windows = 0
        for _ in range(args.repeat):
            # the paths take turns, so a burst of load from elsewhere hits both alike; the fastest run counts
            for name, (seqs, encode) in paths.items():
                model = copy.deepcopy(head)  # the same initial weights every time
                train_epoch(model, loader(seqs), encode, WARMUP_BATCHES)
                seconds, windows = train_epoch(model, loader(seqs), encode, args.batches)
                best[name] = min(best[name], seconds)
        encoded = sum(len(t.frame_index) for t in trials) * views

    epoch = "an epoch" if args.batches is None else f"the first {args.batches} batches of an epoch"
    print(
        f"{epoch}: {windows} windows ({len(args.trials)} trials, window {args.window}, {views} views, "
        f"{size[0]}x{size[1]}, batch {args.batch}); F-CNN widths {args.widths}, {dim} features per frame; "
        f"torch threads: {args.threads}; best of {args.repeat}"
    )
    print(f"feature cache, built once:      {encode_s:7.2f} s ({encoded} frames encoded)")
    print(f"(a) GRU on cached features:     {best['features']:7.2f} s ({windows / best['features']:,.0f} windows/s)")
    print(
        f"(b) GRU through the frozen CNN: {best['frames']:7.2f} s ({windows / best['frames']:,.0f} windows/s, "
        f"{args.window * views} frames encoded per window)"
    )
    print(f"ratio (b)/(a): {best['frames'] / best['features']:.1f}x (goal >= 20x)")


if __name__ == "__main__":
    main()
