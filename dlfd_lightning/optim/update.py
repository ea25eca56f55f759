"""The Kalman update's arithmetic on the covariance blocks: gains by Cholesky, the symmetric downdate, the trace.

Nothing here knows parameters or optimizer state: tensors of blocks in, tensors out (see the numerics in
:mod:`dlfd_lightning.optim.ekf`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

# Blocks up to this size are downdated with an exactly symmetric update (k x k temporaries); larger ones with
# one in-place GEMM, re-symmetrising one stripe of _STRIPE_ROWS rows per step.
_EXACT_SYMMETRY_MAX = 512
_STRIPE_ROWS = 512


class Gains(NamedTuple):
    """One update's factors, computed without writing to ``P`` or the weights."""

    whitened: Tensor
    """``L^-1 xi``, ``(M, 1)``, with ``S = L L^T``; its squared norm is the NIS."""
    gains: list[Tensor]
    """``C = P G^T L^-T`` per block set, ``(nb, k, M)``; ``P -= C C^T`` is the downdate."""
    deltas: list[Tensor]
    """``K xi = C L^-1 xi`` per block set, ``(nb, k)``: the weight changes."""
    checks: list[Tensor]
    """Boolean scalars, all true when ``S`` is positive definite and the gains and changes are finite."""


def gains(covs: Sequence[Tensor], blocks: Sequence[Tensor], xi: Tensor, r: float) -> Gains:
    """The gains of a measurement ``xi`` ``(M,)`` with block Jacobians ``(nb, k, M)`` and noise ``R = r I``."""
    rows = xi.numel()
    p_jac = [cov @ g for cov, g in zip(covs, blocks, strict=True)]  # [(nb, k, M)]: P G^T per block
    s = torch.eye(rows, dtype=torch.float64, device=xi.device) * r  # (M, M)
    for g, pg in zip(blocks, p_jac, strict=True):
        s += (g.mT @ pg).sum(dim=0)  # (M, M)
    chol, info = torch.linalg.cholesky_ex(s)  # S = L L^T
    z = torch.linalg.solve_triangular(chol, xi[:, None], upper=False)  # (M, 1): L^-1 xi
    # C = P G^T L^-T, per block: (nb, k, M)
    cs = [torch.linalg.solve_triangular(chol, pg.mT, upper=False).mT for pg in p_jac]
    deltas = [(c @ z).squeeze(-1) for c in cs]  # (nb, k): K xi = C L^-1 xi
    checks = [info == 0]
    # sum(C^2) bounds every entry of C C^T, so a finite sum means a finite downdate.
    checks += [torch.isfinite(c.square().sum()) for c in cs]
    checks += [torch.isfinite(d).all() for d in deltas]
    return Gains(z, cs, deltas, checks)


def downdate_(covs: Sequence[Tensor], cs: Sequence[Tensor], q: float, step: int) -> None:
    """In place ``P <- P - C C^T + Q`` for every block set, ``Q = q I``."""
    for cov, c in zip(covs, cs, strict=True):
        _symmetric_downdate_(cov, c, step)  # P -= C C^T
        if q:
            cov.diagonal(dim1=-2, dim2=-1).add_(q)  # + Q


def trace(covs: Sequence[Tensor]) -> Tensor:
    """Trace of the block-diagonal ``P``, a float64 scalar tensor."""
    return torch.stack([c.diagonal(dim1=-2, dim2=-1).sum() for c in covs]).sum()


def _symmetric_outer(c: Tensor) -> Tensor:
    """``c @ c^T`` for a batch ``(b, t, M)``, made exactly symmetric by averaging with its transpose."""
    outer = torch.bmm(c, c.mT)  # (b, t, t)
    return (outer + outer.mT).mul_(0.5)  # a + b == b + a in floating point: bitwise symmetric


def _symmetric_downdate_(cov: Tensor, gain: Tensor, step: int) -> None:
    """In place ``cov -= gain @ gain^T`` for every block, keeping the blocks symmetric.

    Args:
        cov: ``(num_blocks, k, k)`` symmetric blocks.
        gain: ``(num_blocks, k, M)``.
        step: Update count; picks the stripe that large blocks re-symmetrise this time.
    """
    k = cov.shape[-1]
    if k <= _EXACT_SYMMETRY_MAX:
        cov.sub_(_symmetric_outer(gain))  # small blocks: k x k temporaries are cheap, symmetry exact
        return
    rows = _STRIPE_ROWS
    stripes = -(-k // rows)
    i = step % stripes * rows
    e = min(i + rows, k)
    for block, c in zip(cov, gain, strict=True):  # (k, k), (k, M)
        # One fused pass over P. The same operand on both sides makes the update symmetric in exact
        # arithmetic, and MKL's GEMM rounds (i, j) and (j, i) alike, but no BLAS promises that; a full
        # symmetrisation needs transposed reads that cost more than the update itself in torch on CPU. So
        # mirror one stripe per step: any rounding asymmetry is erased every `stripes` steps, not accumulated.
        block.addmm_(c, c.T, alpha=-1.0)
        diag = block[i:e, i:e]  # (T, T)
        diag.copy_(diag.triu() + diag.triu(1).T)
        if e < k:
            block[e:, i:e].copy_(block[i:e, e:].T)  # (k - e, T)
