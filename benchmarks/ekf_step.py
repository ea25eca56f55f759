"""One global-EKF step against streaming the covariance's bytes through memory three times.

The step reads ``P`` once (``P G^T``) and reads and writes it once (the symmetric rank-``m`` downdate), so its
bound is a few passes over ``P``. Measured in the same run: three in-place ``add_`` passes over a float64
``n x n`` tensor (each reads and writes every byte, like the downdate) and three ``torch.clone`` passes (which
also pay for allocating and first-touching fresh memory). Goal: step <= 1.5x the three ``add_`` passes.
The median ratio is the headline; the ratio of the best runs is printed too, since other processes on a shared
machine inflate medians.

    python benchmarks/ekf_step.py --weights 4000 --outputs 7
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from torch import nn

from dlfd_lightning.optim.ekf import EKFMeasurement, ExtendedKalmanFilter


def timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--weights", type=int, default=4000)
    parser.add_argument("--outputs", type=int, default=7)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=25)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n, rows = args.weights, args.outputs * args.batch

    weights = nn.Parameter(torch.zeros(n))
    opt = ExtendedKalmanFilter([weights], p0=100.0, r=1.0, r_min=0.01, q=1e-2, q_min=1e-6)
    g = torch.Generator().manual_seed(0)
    measurements = [
        EKFMeasurement(torch.randn(rows, generator=g), 0.1 * torch.randn(rows, n, generator=g)) for _ in range(4)
    ]
    calls = 0

    def closure() -> EKFMeasurement:
        nonlocal calls
        calls += 1
        return measurements[calls % len(measurements)]

    stream = torch.ones(n, n, dtype=torch.float64)

    def three_adds() -> None:
        for _ in range(3):
            stream.add_(1.0)

    def three_clones() -> None:
        for _ in range(3):
            torch.clone(stream)

    step_s, add_s, clone_s = [], [], []
    for fn in (lambda: opt.step(closure), three_adds, three_clones):
        fn()  # warm-up: builds P0, faults pages in
    # Interleave the three so that background load affects each alike; report medians.
    for _ in range(args.repeats):
        step_s.append(timed(lambda: opt.step(closure)))
        add_s.append(timed(three_adds))
        clone_s.append(timed(three_clones))
    step, add, clone = (statistics.median(t) for t in (step_s, add_s, clone_s))
    assert not opt.step(closure).skipped

    p_mb = n * n * 8 / 1e6
    print(f"global EKF, n={n} weights, M={rows} outputs, P float64 ({p_mb:.0f} MB), {args.threads} threads")
    print(f"EKF step:                  {step * 1e3:8.2f} ms (median of {args.repeats})")
    print(f"3 in-place add_ passes:    {add * 1e3:8.2f} ms ({3 * 2 * p_mb / 1e3 / add:.1f} GB/s read+write)")
    print(f"3 torch.clone passes:      {clone * 1e3:8.2f} ms")
    print(f"ratio step / 3 add_ passes:  {step / add:.2f} (goal <= 1.5)")
    print(f"ratio step / 3 clone passes: {step / clone:.2f}")
    # On a shared machine the medians carry other processes' load; the best runs show the code's own cost.
    print(f"ratio of best runs, step / 3 add_ passes: {min(step_s) / min(add_s):.2f}")


if __name__ == "__main__":
    main()
