"""Windows per second served from the frame cache, against a plain memory copy of the same bytes.

Goal: at least 25% of the copy's throughput (window 4, 2 views, about 122x155, batch 64).

    python benchmarks/window_throughput.py --root ../shared/d-lfd --trials 1 2 3 4 5 6
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from dlfd_lightning.core import constants as K
from dlfd_lightning.data.dlfd.reader import read_calibration, read_trial
from dlfd_lightning.data.frames import FrameCache, FrameSpec, VideoJob
from dlfd_lightning.data.state import robot_state
from dlfd_lightning.data.windows import TrialSequence, WindowDataset, collate_windows

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", default=str(REPO.parent / "shared" / "d-lfd"))
    parser.add_argument("--trials", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    parser.add_argument("--views", nargs="+", default=["p1_left", "p2_left"])
    parser.add_argument("--size", type=int, nargs=2, default=[122, 155])
    parser.add_argument("--window", type=int, default=4)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--batches", type=int, default=60)
    parser.add_argument("--cache-dir", default=None, help="reuse a cache folder (default: a fresh temporary one)")
    args = parser.parse_args()
    torch.set_num_threads(2)

    with tempfile.TemporaryDirectory() as tmp:
        cache = FrameCache(Path(args.cache_dir or tmp), FrameSpec(image_size=tuple(args.size)), workers=2)
        sequences = []
        for n in args.trials:
            trial = read_trial(args.root, n, args.views)
            jobs = [VideoJob(trial.videos[v], tuple(trial.frame_index.tolist())) for v in args.views]
            cache.build(jobs)
            sequences.append(
                TrialSequence(n, robot_state(trial), trial.arm2_pose, trial.arm2_next, [cache.open(j) for j in jobs])
            )
        dataset = WindowDataset(sequences, read_calibration(args.root, args.views), window=args.window)
        loader = DataLoader(
            dataset, batch_size=args.batch, shuffle=True, num_workers=0, drop_last=True, collate_fn=collate_windows
        )

        def served() -> tuple[float, int]:
            seen, start = 0, time.perf_counter()
            while seen < args.batches:
                for _ in loader:
                    seen += 1
                    if seen == args.batches:
                        break
            return time.perf_counter() - start, seen * args.batch

        served()  # warm the page cache so both sides read from memory
        window_s, windows = served()
        window_bytes = int(np.prod(next(iter(loader))[K.IMAGES].shape[1:]))

        # the bound: copying the same bytes, batch by batch, from one in-memory array into another
        source = np.random.default_rng(0).integers(0, 255, (args.batch * window_bytes,), dtype=np.uint8)
        target = np.empty_like(source)
        start = time.perf_counter()
        for _ in range(args.batches):
            np.copyto(target, source)
        copy_s = time.perf_counter() - start

    window_rate, copy_rate = windows / window_s, windows / copy_s
    print(f"windows: {len(dataset)} over trials {args.trials}, {window_bytes / 1e6:.2f} MB of pixels each")
    print(f"served from the cache: {window_rate:,.0f} windows/s ({window_rate * window_bytes / 1e9:.2f} GB/s)")
    print(f"plain memory copy:     {copy_rate:,.0f} windows/s ({copy_rate * window_bytes / 1e9:.2f} GB/s)")
    print(f"ratio: {window_rate / copy_rate:.3f} (goal >= 0.25)")


if __name__ == "__main__":
    main()
