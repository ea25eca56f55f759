"""Frames per second into the frame cache from a LeRobotDataset against the d-lfd reader, on the same trials.

The trials are first exported (``export lerobot``, timed: the export's own throughput); then each source reads
every trial's kinematics and builds the frame cache of the same views into a fresh folder:

(a) d-lfd: ``Data/<n>/<view>.mp4`` decoded by OpenCV from the file's start (one trial per file);
(b) LeRobot v3.0: one mp4 per camera holding every episode, each episode decoded by PyAV from a seek to its
    ``from_timestamp``.

Goal: (b) reaches at least 0.8 of (a)'s frames per second (a LeRobot folder is no slower to train from). The
videos are read once before the timed builds, so both find them in the page cache.

    python benchmarks/lerobot_source.py --trials 1-10 --repeat 3
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from _common import DEFAULT_ROOT, parse_trials

from dlfd_lightning.apps.lerobot.export import export_dlfd
from dlfd_lightning.data.frames import FrameCache, FrameSpec
from dlfd_lightning.data.sources import DLfDSource, TrialSource, open_source

GOAL = 0.8


def build(source: TrialSource, trials: list[int], views: list[str], spec: FrameSpec, workers: int) -> tuple[float, int]:
    """Read every trial and build its cache entries in a fresh folder: (seconds, frames stored)."""
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        jobs = [job for n in trials for job in source.jobs(source.read(n, views), views)]
        FrameCache(folder, spec, workers=workers, progress=False).build(jobs)
        return time.perf_counter() - start, sum(len(job.frame_indices) for job in jobs)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="d-lfd root (default: %(default)s)")
    parser.add_argument("--trials", type=parse_trials, default=list(range(1, 11)), help="e.g. 1-10")
    parser.add_argument("--views", nargs="+", default=["p1_left", "p2_left"])
    parser.add_argument("--size", type=int, nargs=2, default=[61, 78], metavar=("H", "W"))
    parser.add_argument("--workers", type=int, default=2, help="videos decoded at once (the data module's default)")
    parser.add_argument("--repeat", type=int, default=3)
    ns = parser.parse_args()
    spec = FrameSpec(image_size=tuple(ns.size))
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        exported = export_dlfd(ns.root, Path(tmp) / "lerobot", views=ns.views, trials=ns.trials, progress=False)
        export_s = time.perf_counter() - start
        sources = {"(a) d-lfd, OpenCV": DLfDSource(ns.root), "(b) LeRobot v3.0, PyAV": open_source(exported)}
        for source in sources.values():  # warm the page cache
            build(source, ns.trials[:1], ns.views, spec, ns.workers)
        rates: dict[str, list[float]] = {name: [] for name in sources}
        frames = 0
        for _ in range(ns.repeat):
            for name, source in sources.items():
                seconds, frames = build(source, ns.trials, ns.views, spec, ns.workers)
                rates[name].append(frames / seconds)
    print(f"trials {ns.trials[0]}-{ns.trials[-1]}, views {ns.views}, {frames} frames at {spec.image_size}, "
          f"{ns.workers} workers, median of {ns.repeat}")  # fmt: skip
    print(f"export lerobot: {export_s:.1f} s, {frames / export_s:.0f} frames/s (full size, h264 encode)")
    for name, values in rates.items():
        print(f"{name:<26} {statistics.median(values):7.0f} frames/s  (runs: {', '.join(f'{v:.0f}' for v in values)})")
    names = list(rates)
    ratio = statistics.median(rates[names[1]]) / statistics.median(rates[names[0]])
    print(f"ratio (b)/(a): {ratio:.2f} (goal >= {GOAL}: {'met' if ratio >= GOAL else 'NOT met'})")


if __name__ == "__main__":
    main()
