"""Time the frame-cache build against a bare OpenCV decode loop over the same videos.

(a) bare loop: one process, cv2.VideoCapture(...).read() of every frame, nothing resized or stored
    (also shown as (a1) with a single-threaded decoder, the decoder the cache uses);
(b) FrameCache.build with workers=0 (decode, resize, write, in this process);
(c) FrameCache.build with --workers threads, each decoding one video straight into its entry's memory map.
Goals: (b)/(a) <= 1.2 (the cache adds little to the decode it cannot avoid), (c)/(b) < 1 (the parallel build
beats the single-process one) and (c)/(a) < 1 (it beats even the bare loop). Each build writes into a fresh
temporary folder; the videos are read once first so that all runs find them in the page cache.

    python benchmarks/cache_build.py --trials 1-10 --repeat 3
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np
from _common import DEFAULT_ROOT, parse_trials

from dlfd_lightning.data.dlfd.reader import read_trial
from dlfd_lightning.data.frames import FrameCache, FrameSpec, VideoJob

DEFAULT_VIEWS = ("p1_left", "p1_right", "p2_left", "p2_right")


def bare_decode(paths: Sequence[Path], threads: int = 0) -> list[int]:
    """(a): read every frame of every video; returns the frame count of each.

    threads=0 is OpenCV's default decoder (a thread per core), what a plain loop gets; threads=1 is the
    single-threaded decoder that the cache itself uses, shown as a stricter reference.
    """
    counts = []
    for path in paths:
        params = [cv2.CAP_PROP_N_THREADS, threads] if threads else []
        capture = cv2.VideoCapture(str(path), cv2.CAP_ANY, params)
        n = 0
        while capture.read()[0]:
            n += 1
        capture.release()
        counts.append(n)
    return counts


def sample_frames(root: Path, trial: int, views: Sequence[str]) -> tuple[int, ...]:
    """The video frame of each robot sample, from the reader (the sync rule of FORMAT.md)."""
    return tuple(read_trial(root, trial, views).frame_index.tolist())


def cpu_seconds() -> float:
    """CPU time of this process (all its threads) and of its finished children, user plus system."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def measure(run: Callable[[], object]) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of one call."""
    wall, cpu = time.perf_counter(), cpu_seconds()
    run()
    return time.perf_counter() - wall, cpu_seconds() - cpu


def best_times(repeat: int, runs: Sequence[Callable[[], tuple[float, float]]]) -> list[tuple[float, float]]:
    """The shortest wall and CPU time of each run over `repeat` rounds.

    The runs take turns within a round, so a burst of load from elsewhere on the machine hits all of them
    alike instead of one; the minimum is the run least disturbed. CPU time counts the work done, which other
    load on a shared machine disturbs much less than wall time.
    """
    best = [(float("inf"), float("inf"))] * len(runs)
    for _ in range(repeat):
        for i, run in enumerate(runs):
            wall, cpu = run()
            best[i] = (min(best[i][0], wall), min(best[i][1], cpu))
    return best


def time_bare(paths: Sequence[Path], threads: int = 0) -> tuple[float, float]:
    return measure(lambda: bare_decode(paths, threads))


def time_build(jobs: Sequence[VideoJob], spec: FrameSpec, workers: int) -> tuple[float, float]:
    """Times of one build into a fresh folder; removing the folder afterwards is not counted."""
    with tempfile.TemporaryDirectory(prefix="frame-cache-bench-") as tmp:
        return measure(lambda: FrameCache(tmp, spec, workers=workers, progress=False).build(jobs))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="d-lfd root (default: %(default)s)")
    parser.add_argument("--trials", type=parse_trials, default=list(range(1, 11)), help="e.g. 1-10 or 1,5,9")
    parser.add_argument("--views", nargs="+", default=list(DEFAULT_VIEWS))
    parser.add_argument("--size", type=int, nargs=2, default=[122, 155], metavar=("H", "W"))
    parser.add_argument("--grayscale", action="store_true")
    parser.add_argument("--workers", type=int, default=2, help="decoding threads of run (c)")
    parser.add_argument(
        "--indices",
        choices=("samples", "all"),
        default="samples",
        help="cache the frames of the robot samples (what training uses) or every frame (the most work)",
    )
    parser.add_argument("--repeat", type=int, default=1, help="runs of each measurement; the best is kept")
    args = parser.parse_args(argv)

    paths = [args.root / "Data" / str(trial) / f"{view}.mp4" for trial in args.trials for view in args.views]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        parser.error(f"{len(missing)} video(s) not found, first: {missing[0]}")
    for path in paths:  # warm the page cache, so no run pays for the disk
        path.read_bytes()

    counts = bare_decode(paths)
    if args.indices == "all":
        jobs = [VideoJob(p, tuple(range(n))) for p, n in zip(paths, counts, strict=True)]
    else:
        jobs = [VideoJob(p, sample_frames(args.root, int(p.parent.name), args.views)) for p in paths]
    spec = FrameSpec(image_size=(args.size[0], args.size[1]), grayscale=args.grayscale)
    stored = sum(len(j.frame_indices) for j in jobs)
    print(
        f"{len(paths)} videos ({len(args.trials)} trials x {len(args.views)} views), "
        f"{sum(counts)} frames decoded, "
        f"{stored} stored ({args.indices}) at {spec.image_size} {'grey' if spec.grayscale else 'RGB'}; "
        f"OpenCV {cv2.__version__}, {cv2.getNumberOfCPUs()} CPUs, best of {args.repeat}"
    )

    # sanity: the parallel build writes exactly what the in-process one writes
    with tempfile.TemporaryDirectory() as a, tempfile.TemporaryDirectory() as b:
        serial, parallel = (FrameCache(d, spec, workers=w, progress=False) for d, w in ((a, 0), (b, args.workers)))
        sample = jobs[:: max(1, len(jobs) // 4)]
        serial.build(sample)
        parallel.build(sample)
        if not all(np.array_equal(serial.open(j), parallel.open(j)) for j in sample):
            raise SystemExit("parallel and in-process builds differ")

    load_before = os.getloadavg()[0]
    (t_bare, c_bare), (t_bare1, c_bare1), (t_serial, c_serial), (t_parallel, c_parallel) = best_times(
        args.repeat,
        [
            lambda: time_bare(paths),
            lambda: time_bare(paths, threads=1),
            lambda: time_build(jobs, spec, 0),
            lambda: time_build(jobs, spec, args.workers),
        ],
    )

    total = sum(counts)
    print(f"{'':<26}{'wall':>9}  {'frames/s':>8}  {'CPU':>9}")
    for label, wall, cpu in (
        ("(a) bare decode loop", t_bare, c_bare),
        ("(a1) same, 1 thread", t_bare1, c_bare1),
        ("(b) build, workers=0", t_serial, c_serial),
        (f"(c) build, workers={args.workers}", t_parallel, c_parallel),
    ):
        print(f"{label:<26}{wall:7.2f} s  {total / wall:8.0f}  {cpu:7.2f} s")
    for name, wall, cpu, goal, met in (
        ("(b)/(a)", t_serial / t_bare, c_serial / c_bare, "<= 1.2", t_serial / t_bare <= 1.2),
        ("(c)/(b)", t_parallel / t_serial, c_parallel / c_serial, "<  1.0", t_parallel / t_serial < 1.0),
        ("(c)/(a)", t_parallel / t_bare, c_parallel / c_bare, "<  1.0", t_parallel / t_bare < 1.0),
    ):
        print(f"{name} = {wall:.2f} wall, {cpu:.2f} CPU  (goal {goal}: {'met' if met else 'MISSED'})")
    print(f"(b)/(a1) = {t_serial / t_bare1:.2f} wall, {c_serial / c_bare1:.2f} CPU  (no goal: the stricter reference)")
    print(
        f"load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after, on {os.cpu_count()} CPUs "
        "(wall-time ratios only mean something on an otherwise idle machine)"
    )


if __name__ == "__main__":
    main()
