"""The round trip d-lfd -> LeRobot -> the package, trial by trial: kinematics compared bit for bit, frames after the
frame cache's resize compared in grey levels (mean, 99th percentile and largest absolute difference of 255).

    python -m dlfd_lightning export lerobot --root ../shared/d-lfd --out exports/dlfd_lerobot --views p1_left p2_left
    python benchmarks/lerobot_round_trip.py --lerobot exports/dlfd_lerobot --trials 1-50
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _common import DEFAULT_ROOT, parse_trials
from tqdm import tqdm

from dlfd_lightning.data.dlfd.reader import KINEMATICS
from dlfd_lightning.data.frames import FrameCache, FrameSpec
from dlfd_lightning.data.sources import DLfDSource, open_source


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="d-lfd root (default: %(default)s)")
    parser.add_argument("--lerobot", type=Path, required=True, help="its export (export lerobot)")
    parser.add_argument("--trials", type=parse_trials, default=list(range(1, 51)))
    parser.add_argument("--views", nargs="+", default=["p1_left", "p2_left"])
    parser.add_argument("--size", type=int, nargs=2, default=[61, 78], metavar=("H", "W"))
    parser.add_argument("--cache_dir", type=Path, default=Path.home() / ".cache" / "dlfd_lightning" / "frames")
    ns = parser.parse_args()
    dlfd, lerobot = DLfDSource(ns.root), open_source(ns.lerobot)
    cache = FrameCache(ns.cache_dir, FrameSpec(image_size=tuple(ns.size)), workers=2, progress=False)
    exact, errors = 0, {view: [] for view in ns.views}
    for number in tqdm(ns.trials, desc="round trip", unit="trial"):
        a, b = dlfd.read(number, ns.views), lerobot.read(number, ns.views)
        exact += all(np.array_equal(getattr(a, name), getattr(b, name)) for name in KINEMATICS)
        jobs_a, jobs_b = dlfd.jobs(a, ns.views), lerobot.jobs(b, ns.views)
        cache.build([*jobs_a, *jobs_b])
        for view, ja, jb in zip(ns.views, jobs_a, jobs_b, strict=True):
            errors[view].append(np.abs(cache.open(ja).astype(np.int16) - cache.open(jb)).ravel())
    print(f"kinematics bit for bit ({', '.join(KINEMATICS)}): {exact} of {len(ns.trials)} trials")
    print(f"frames at {ns.size[0]}x{ns.size[1]}, |d-lfd - LeRobot| in grey levels of 255:")
    print(f"{'view':<10} {'mean':>6} {'p99':>5} {'max':>5}")
    for view, parts in errors.items():
        values = np.concatenate(parts)
        print(f"{view:<10} {values.mean():6.2f} {np.percentile(values, 99):5.0f} {values.max():5d}")


if __name__ == "__main__":
    main()
