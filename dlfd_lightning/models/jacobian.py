"""Per-sample Jacobians of a model's outputs with respect to its weights, for Kalman-filter training.

:func:`batched_jacobian` is the fast path: ``torch.func.jacrev`` of a ``functional_call`` of the model on one
sample, ``vmap``-ed over the batch, so all ``B * m`` vector-Jacobian products run as batched tensor ops rather
than ``B * m`` autograd passes. :func:`jacobian_loop` is the plain per-output autograd reference.

Column order (both functions): the parameters in ``params`` order, default ``model.parameters()`` order, each
flattened row-major and concatenated. Pass ``params=optimizer.params`` to get exactly the columns
:class:`~dlfd_lightning.optim.ekf.ExtendedKalmanFilter` expects; parameters of the model not in ``params`` are
held fixed.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn
from torch.func import functional_call, jacrev, vmap


def _named(model: nn.Module, params: Sequence[Tensor] | None) -> list[tuple[str, Tensor]]:
    """``(name, parameter)`` pairs in the requested order, validating that each belongs to ``model``."""
    named: list[tuple[str, Tensor]] = list(model.named_parameters())
    if params is None:
        return named
    names = {id(p): n for n, p in named}
    missing = [i for i, p in enumerate(params) if id(p) not in names]
    if missing:
        raise ValueError(
            f"jacobian: params[{missing[0]}] is not a parameter of {type(model).__name__}; pass the "
            "optimizer's params (optimizer.params) of an optimizer built on this model's parameters"
        )
    return [(names[id(p)], p) for p in params]


def _batch_size(inputs: Sequence[Tensor | None]) -> int:
    """Leading size shared by the tensor inputs."""
    sizes = {a.shape[0] for a in inputs if isinstance(a, Tensor)}
    if not sizes:
        raise ValueError("jacobian: needs at least one tensor input batched along dim 0, got none")
    if len(sizes) != 1:
        raise ValueError(
            f"jacobian: the tensor inputs must share one batch size along dim 0, got sizes {sorted(sizes)}"
        )
    return sizes.pop()


def batched_jacobian(
    model: nn.Module,
    *inputs: Tensor | None,
    params: Sequence[Tensor] | None = None,
    chunk_size: int | None = None,
) -> tuple[Tensor, Tensor]:
    """Outputs and per-sample output-weight Jacobians with ``torch.func`` (reverse mode, vmapped).

    Each sample ``b`` is run as a batch of one, ``model(inputs[0][b:b+1], inputs[1][b:b+1], ...)``, so the
    model must treat samples independently (no batch norm in training mode, no dropout unless it is off).

    Args:
        model: Maps a batch ``(B, ...)`` to outputs ``(B, ...)``; per-sample outputs are flattened to ``m``.
        *inputs: Positional model inputs, each batched along dim 0 (``None`` passes through unbatched, e.g. an
            absent pad mask).
        params: Parameters to differentiate, in column order; default every parameter in
            ``model.parameters()`` order.
        chunk_size: Passed to ``jacrev`` to bound memory (``None``: all ``m`` outputs at once).

    Returns:
        ``(outputs, jacobian)``: outputs ``(B, m)`` and ``jacobian`` ``(B, m, n)``, detached, in the model's
        dtype, with columns in the module docstring's order.

    Raises:
        ValueError: If a tensor in ``params`` is not a parameter of ``model`` or the inputs' batch sizes differ.
    """
    named = _named(model, params)
    _batch_size(inputs)
    weights = {n: p.detach() for n, p in named}
    in_dims: tuple[int | None, ...] = tuple(0 if isinstance(a, Tensor) else None for a in inputs)

    def one_sample(w: dict[str, Tensor], *sample: Tensor | None) -> tuple[Tensor, Tensor]:
        batch_of_one = tuple(a.unsqueeze(0) if isinstance(a, Tensor) else a for a in sample)
        out = functional_call(model, w, batch_of_one).reshape(-1)  # (m,)
        return out, out  # the second copy comes back as jacrev's auxiliary output

    jac_fn = jacrev(one_sample, argnums=0, has_aux=True, chunk_size=chunk_size)
    jac, outputs = vmap(jac_fn, in_dims=(None, *in_dims))(weights, *inputs)  # {name: (B, m, *p.shape)}, (B, m)
    b, m = outputs.shape
    flat = torch.cat([jac[n].reshape(b, m, -1) for n, _ in named], dim=-1)  # (B, m, n)
    return outputs, flat


def jacobian_loop(
    model: nn.Module,
    *inputs: Tensor | None,
    params: Sequence[Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """Reference implementation of :func:`batched_jacobian`: one autograd pass per scalar output.

    Slow (``B * m`` backward passes); for tests and benchmarks.

    Args:
        model: As for :func:`batched_jacobian`.
        *inputs: As for :func:`batched_jacobian`.
        params: As for :func:`batched_jacobian`.

    Returns:
        ``(outputs, jacobian)``: ``(B, m)`` and ``(B, m, n)``, detached, same column order.
    """
    named = _named(model, params)
    b = _batch_size(inputs)
    tensors = [p for _, p in named]
    with torch.enable_grad():
        outputs: Tensor = model(*inputs).reshape(b, -1)  # (B, m)
        rows = []
        for value in outputs.reshape(-1):  # the B * m backward passes torch.func batches away
            grads = torch.autograd.grad(value, tensors, retain_graph=True, allow_unused=True)
            flat = [(torch.zeros_like(p) if g is None else g).reshape(-1) for g, p in zip(grads, tensors, strict=True)]
            rows.append(torch.cat(flat))  # (n,)
    jac = torch.stack(rows).reshape(b, outputs.shape[1], -1)  # (B, m, n)
    return outputs.detach(), jac
