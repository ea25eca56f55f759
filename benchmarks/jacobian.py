"""Per-sample output Jacobians: vmapped ``torch.func.jacrev`` against one autograd pass per output, and the
written-out backpropagation (``RecurrentMLP.weight_jacobian``, the band's) against ``torch.func``.

Default RMLP (80 -> 20 -> 7, 1787 weights), window 4, batch 32, with a pad mask. Goals: torch.func >= 3x faster
than the loop; the written-out Jacobian no slower than torch.func (it replaces it in the band, for export).

    python benchmarks/jacobian.py --batch 32 --window 4
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from dlfd_lightning.models.jacobian import batched_jacobian, jacobian_loop
from dlfd_lightning.models.rmlp import RecurrentMLP


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--window", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    model = RecurrentMLP()  # 80 -> 20 -> 7
    x = torch.randn(args.batch, args.window, 80)
    mask = torch.zeros(args.batch, args.window, dtype=torch.bool)
    mask[: args.batch // 4, :1] = True  # some windows start before their trial

    fast_s, loop_s, written_s = [], [], []
    _, fast = batched_jacobian(model, x, mask)  # warm-up
    _, loop = jacobian_loop(model, x, mask)
    torch.testing.assert_close(fast, loop, rtol=1e-5, atol=1e-6)
    filter_order = [p for group in model.layer_param_groups() for p in group["params"]]  # weight_jacobian's columns
    _, ordered = batched_jacobian(model, x, mask, params=filter_order)
    torch.testing.assert_close(model.weight_jacobian(x, mask)[1], ordered, rtol=1e-5, atol=1e-6)
    for _ in range(args.repeats):  # interleaved, medians: background load hits both alike
        start = time.perf_counter()
        batched_jacobian(model, x, mask)
        fast_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        jacobian_loop(model, x, mask)
        loop_s.append(time.perf_counter() - start)
        start = time.perf_counter()
        with torch.no_grad():
            model.weight_jacobian(x, mask)
        written_s.append(time.perf_counter() - start)
    fast_t, loop_t, written_t = (statistics.median(s) for s in (fast_s, loop_s, written_s))

    n = sum(p.numel() for p in model.parameters())
    print(f"RMLP 80 -> 20 -> 7 ({n} weights), window {args.window}, batch {args.batch}, {args.threads} threads")
    print(f"torch.func (vmap of jacrev):   {fast_t * 1e3:8.2f} ms (median of {args.repeats})")
    print(f"autograd loop ({args.batch * 7} passes): {loop_t * 1e3:8.2f} ms")
    print(f"ratio loop / torch.func: {loop_t / fast_t:.1f}x (goal >= 3)")
    print(f"ratio of best runs:      {min(loop_s) / min(fast_s):.1f}x")
    print(f"written out (weight_jacobian): {written_t * 1e3:8.2f} ms")
    print(f"ratio torch.func / written out: {fast_t / written_t:.1f}x (goal >= 1)")


if __name__ == "__main__":
    main()
