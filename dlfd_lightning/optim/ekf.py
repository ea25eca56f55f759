"""Extended Kalman filter training as a :class:`torch.optim.Optimizer`.

The network's weights ``w`` (all parameters of all groups, flattened in order, see
:attr:`ExtendedKalmanFilter.params`) are the state of a Kalman filter whose measurement model is the network
itself. One step, for an innovation ``xi = y - y_hat`` of ``M`` scalars (a minibatch of ``B`` windows with
``m`` outputs each is one multi-stream update of size ``M = B * m``) and the Jacobian ``G = dy_hat / dw`` of
shape ``(M, n)`` (so the textbook ``H`` is ``G^T``, ``n x M``)::

    S = R + G P G^T                  innovation covariance, (M, M); A = S^-1
    K = P G^T A                      Kalman gain, (n, M)
    w <- w + K xi
    P <- P - K G P + Q

with ``P0 = p0 I``, ``R = r I`` and ``Q = q I``; ``q`` and ``r`` are annealed exponentially from their start to
their floor over ``anneal_steps`` updates.

The decoupled filter (DEKF, Puskorius & Feldkamp 1991) keeps ``P`` block diagonal. The blocks are chosen by
``mode``:

* ``"global"``: one block over every weight (the full EKF).
* ``"group"``: one block per parameter group.
* ``"layer"``: one block per parameter tensor.
* ``"neuron"``: within each parameter group, block ``i`` holds slice ``i`` (along dim 0) of every tensor of
  the group. Put one layer's ``weight``, ``bias`` (and recurrent weight) in one group and each block is the
  set of weights feeding one neuron: the node-decoupled EKF. Every tensor of a group must share its leading
  size.

All blocks share the one innovation covariance ``S``, so a single block in any mode is exactly the global
filter.

Closure contract:
    ``step(closure)`` calls ``closure()`` (with gradients enabled) exactly once. The closure runs the forward
    pass at the current weights and returns an :class:`EKFMeasurement` (a plain ``(innovation, jacobian)`` or
    ``(innovation, jacobian, loss)`` tuple is accepted too):

    * ``innovation``: ``y - y_hat``, shape ``(M,)`` or ``(B, m)`` (flattened row-major to ``M = B * m``).
    * ``jacobian``: ``d y_hat / d w`` with one row per innovation entry, in the same row-major order: a tensor
      ``(M, n)`` or ``(B, m, n)`` whose columns follow :attr:`ExtendedKalmanFilter.params` (each tensor
      flattened row-major), or a sequence with one tensor per parameter in that order, each
      ``(M, *p.shape)`` or ``(B, m, *p.shape)``. :func:`dlfd_lightning.models.jacobian.batched_jacobian`
      called with ``params=optimizer.params`` returns exactly this.
    * ``loss``: optional, passed back untouched in the step's :class:`EKFStepResult` for logging.

    No ``backward`` is needed. This is the shape Lightning's manual optimisation expects:
    ``opt.step(closure=closure)`` runs the closure through Lightning's hooks and returns the step's result.

Numerics: ``P`` is kept in float64 whatever the weights' dtype (also through ``load_state_dict``, which torch
would otherwise cast to the parameter's dtype). ``S`` is factored by Cholesky, ``S = L L^T``; with
``C = P G^T L^-T`` the update is ``w += C (L^-1 xi)`` and ``P -= C C^T``, a rank-``M`` downdate that is
symmetric by construction (unlike ``P - K G P``), so a step reads ``P`` once (``P G^T``) and reads and writes it
once (the downdate). Blocks of up to 512 weights are kept exactly symmetric; larger ones are downdated by one
in-place GEMM and one stripe of 512 rows is mirrored per step, so rounding asymmetry cannot accumulate (on MKL
the GEMM is bitwise symmetric anyway). A non-finite innovation, Jacobian, covariance or gain, or an ``S`` that
is not positive definite, skips the update: weights and ``P`` are left untouched, the ``skipped`` counter is
incremented and a :class:`RuntimeWarning` is issued.

State: everything lives in ``self.state`` so :meth:`torch.optim.Optimizer.state_dict` checkpoints it:
``state[params[0]]`` holds ``step`` (updates applied; the schedules follow it, so skipped steps do not
anneal), ``skipped``, and the ``q`` and ``r`` of the last update; each block set's owner parameter holds
``covariance``, a float64 tensor ``(num_blocks, k, k)``.

Distributed training: the filter itself knows nothing of processes. Under DDP every rank must apply the same
update, so the closure gathers the innovations and Jacobians of all ranks (in rank order) and returns the
stacked measurement; :class:`~dlfd_lightning.tasks.kf_rmlp.KFRMLPTask` does so, and ``P`` and the weights
stay equal on every rank.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from itertools import chain
from typing import Any, Literal, NamedTuple, get_args

import torch
from torch import Tensor

EKFMode = Literal["global", "group", "layer", "neuron"]

# Blocks up to this size are downdated with an exactly symmetric update (k x k temporaries); larger ones with
# one in-place GEMM, re-symmetrising one stripe of _STRIPE_ROWS rows per step.
_EXACT_SYMMETRY_MAX = 512
_STRIPE_ROWS = 512

# Keys of the filter-wide hyperparameters; one innovation covariance couples all groups, so they cannot differ
# between parameter groups.
_FILTER_KEYS = ("p0", "r", "r_min", "q", "q_min", "anneal_steps", "mode")


class EKFMeasurement(NamedTuple):
    """What the closure passed to :meth:`ExtendedKalmanFilter.step` returns.

    Attributes:
        innovation: ``y - y_hat``, shape ``(M,)`` or ``(B, m)``.
        jacobian: ``d y_hat / d w``: ``(M, n)``, ``(B, m, n)``, or one tensor per parameter, each
            ``(M, *p.shape)`` or ``(B, m, *p.shape)``, in :attr:`ExtendedKalmanFilter.params` order.
        loss: Anything to hand back in :attr:`EKFStepResult.loss` (e.g. the batch's mean squared error).
    """

    innovation: Tensor
    jacobian: Tensor | Sequence[Tensor]
    loss: Tensor | None = None


@dataclass(frozen=True)
class EKFStepResult:
    """Diagnostics of one :meth:`ExtendedKalmanFilter.step`.

    Attributes:
        loss: The closure's ``loss``, untouched.
        innovation_norm: Euclidean norm of the innovation, float64 scalar tensor.
        nis: Normalised innovation squared ``xi^T S^-1 xi``; its mean is ``num_outputs`` when the filter's
            covariances are consistent with its errors. NaN when the step was skipped.
        trace_p: Trace of ``P`` after the step (before it when skipped), float64 scalar tensor.
        skipped: Whether the update was skipped because something was non-finite or ``S`` was not positive
            definite.
        q: Process noise used by this step.
        r: Measurement noise used by this step.
        num_outputs: ``M``, the number of scalar measurements in the update.
    """

    loss: Tensor | None
    innovation_norm: Tensor
    nis: Tensor
    trace_p: Tensor
    skipped: bool
    q: float
    r: float
    num_outputs: int


@dataclass(frozen=True)
class _BlockSet:
    """Blocks of equal size whose covariances are stored together, ``(num_blocks, block_size, block_size)``.

    Attributes:
        owner: Index into the flat parameter list of the parameter whose state holds the covariance.
        num_blocks: How many blocks the set has.
        block_size: Weights per block.
        segments: ``(start, length)`` column ranges of the flat weight vector; each range is split evenly over
            the blocks (block ``i`` takes the ``i``-th ``length // num_blocks`` columns of every range).
    """

    owner: int
    num_blocks: int
    block_size: int
    segments: tuple[tuple[int, int], ...]


def _annealed(start: float, end: float, step: int, steps: int) -> float:
    """Exponential interpolation from ``start`` (step 0) to ``end`` (step ``steps`` and after)."""
    if start == end or step >= steps:
        return end
    return start * math.pow(end / start, step / steps)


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


class ExtendedKalmanFilter(torch.optim.Optimizer):
    """Global or decoupled extended Kalman filter over a network's weights.

    See the module docstring for the equations, the block modes and the closure contract.

    Args:
        params: Parameters or parameter groups, as for any torch optimizer. The flat weight order is groups
            in order, parameters in order within a group, each flattened row-major.
        p0: Initial covariance ``P0 = p0 I`` (literature: around 100 for weights of order one).
        r: Measurement noise variance ``R = r I`` at step 0.
        r_min: Floor that ``r`` decays to exponentially over ``anneal_steps`` updates; ``r_min == r`` keeps it
            fixed.
        q: Process noise variance ``Q = q I`` at step 0; it keeps ``P`` from collapsing and lets the filter
            keep learning.
        q_min: Floor that ``q`` decays to exponentially over ``anneal_steps`` updates; ``q_min == q`` keeps it
            fixed.
        anneal_steps: Number of applied updates over which ``q`` and ``r`` go from start to floor; 0 uses the
            floors from the first step.
        mode: Block structure of ``P``: ``"global"``, ``"group"``, ``"layer"`` or ``"neuron"``.

    Raises:
        ValueError: On a non-positive ``p0`` or ``r``, a floor above its start, a zero floor with a non-zero
            start, a negative ``anneal_steps``, an unknown ``mode``, a group overriding a filter-wide setting,
            or (``"neuron"``) a group whose tensors do not share a leading size.

    Example:
        >>> from dlfd_lightning.models.jacobian import batched_jacobian
        >>> model = torch.nn.Linear(3, 2)
        >>> opt = ExtendedKalmanFilter(model.parameters(), q=0.0, q_min=0.0)
        >>> x, y = torch.randn(4, 3), torch.randn(4, 2)
        >>> def closure() -> EKFMeasurement:
        ...     y_hat, jac = batched_jacobian(model, x, params=opt.params)  # (4, 2), (4, 2, 8)
        ...     return EKFMeasurement(y - y_hat, jac)
        >>> result = opt.step(closure)
        >>> result.skipped
        False
    """

    def __init__(
        self,
        params: Iterable[Tensor] | Iterable[dict[str, Any]],
        p0: float = 100.0,
        r: float = 1.0,
        r_min: float = 0.01,
        q: float = 1e-2,
        q_min: float = 1e-6,
        anneal_steps: int = 10_000,
        mode: EKFMode = "global",
    ) -> None:
        if not p0 > 0:
            raise ValueError(f"ExtendedKalmanFilter: p0 must be > 0 (P0 = p0 I is a covariance), got {p0}")
        for name, start, floor, strict in (("r", r, r_min, True), ("q", q, q_min, False)):
            if not (start > 0 if strict else start >= 0):
                bound = "> 0" if strict else ">= 0"
                raise ValueError(f"ExtendedKalmanFilter: {name} must be {bound}, got {start}")
            if not 0 <= floor <= start:
                raise ValueError(
                    f"ExtendedKalmanFilter: {name}_min must lie in [0, {name}={start}] "
                    f"(it is annealed downwards), got {floor}"
                )
            if floor == 0 and start != 0:
                raise ValueError(
                    f"ExtendedKalmanFilter: {name}_min=0 cannot be reached by exponential annealing from "
                    f"{name}={start}; use a small positive floor such as {start * 1e-4:g}, or {name}_min={start}"
                )
        if anneal_steps < 0:
            raise ValueError(f"ExtendedKalmanFilter: anneal_steps must be >= 0, got {anneal_steps}")
        if mode not in get_args(EKFMode):
            raise ValueError(f"ExtendedKalmanFilter: mode must be one of {get_args(EKFMode)}, got {mode!r}")
        defaults: dict[str, Any] = {
            "p0": float(p0),
            "r": float(r),
            "r_min": float(r_min),
            "q": float(q),
            "q_min": float(q_min),
            "anneal_steps": int(anneal_steps),
            "mode": mode,
        }
        super().__init__(params, defaults)
        self._layout = self._build_layout()

    # ---------------------------------------------------------------------------------------------------------
    # Layout

    @property
    def params(self) -> list[Tensor]:
        """All parameters in the flat weight order: groups in order, parameters in order within a group."""
        return list(chain.from_iterable(g["params"] for g in self.param_groups))

    @property
    def num_weights(self) -> int:
        """Total number of scalar weights ``n`` (columns of the Jacobian)."""
        return sum(p.numel() for p in self.params)

    @property
    def mode(self) -> EKFMode:
        """The block structure of ``P``."""
        mode: EKFMode = self.param_groups[0]["mode"]
        return mode

    def add_param_group(self, param_group: dict[str, Any]) -> None:
        """Add a parameter group; its weights start with covariance ``p0 I``, uncorrelated with the others.

        Args:
            param_group: As for :meth:`torch.optim.Optimizer.add_param_group`.
        """
        super().add_param_group(param_group)
        if hasattr(self, "_layout"):
            if self.state:
                raise ValueError(
                    "ExtendedKalmanFilter: cannot add a parameter group after the first step; the covariance "
                    "blocks are already built. Create the optimizer with all groups."
                )
            self._layout = self._build_layout()

    def _build_layout(self) -> list[_BlockSet]:
        """Validate the groups and lay out the covariance blocks for the current mode."""
        first = self.param_groups[0]
        for i, group in enumerate(self.param_groups):
            for key in _FILTER_KEYS:
                if group[key] != first[key]:
                    raise ValueError(
                        f"ExtendedKalmanFilter: param group {i} sets {key}={group[key]!r} but group 0 has "
                        f"{first[key]!r}; the filter has one setting for all groups, pass it to the optimizer "
                        "instead of a group"
                    )
        mode = self.mode
        sizes = [p.numel() for p in self.params]
        offsets = [0, *list(_cumsum(sizes))]
        layout: list[_BlockSet] = []
        if mode == "global":
            layout.append(_BlockSet(0, 1, offsets[-1], ((0, offsets[-1]),)))
            return layout
        index = 0
        for g, group in enumerate(self.param_groups):
            members = list(range(index, index + len(group["params"])))
            index += len(members)
            if not members:
                continue
            if mode == "group":
                start, stop = offsets[members[0]], offsets[members[-1] + 1]
                layout.append(_BlockSet(members[0], 1, stop - start, ((start, stop - start),)))
            elif mode == "layer":
                layout.extend(_BlockSet(j, 1, sizes[j], ((offsets[j], sizes[j]),)) for j in members)
            else:
                shapes = [tuple(p.shape) for p in group["params"]]
                leading = {s[0] if s else None for s in shapes}
                if len(leading) != 1 or None in leading:
                    raise ValueError(
                        f"ExtendedKalmanFilter(mode='neuron'): param group {g} has tensors of shapes {shapes}; "
                        "every tensor of a group must have the same leading size (one slice per neuron). Pass "
                        "one group per layer, e.g. RecurrentMLP.layer_param_groups()"
                    )
                neurons = shapes[0][0]
                layout.append(
                    _BlockSet(
                        members[0],
                        neurons,
                        sum(sizes[j] // neurons for j in members),
                        tuple((offsets[j], sizes[j]) for j in members),
                    )
                )
        return layout

    # ---------------------------------------------------------------------------------------------------------
    # State

    def _filter_state(self) -> dict[str, Any]:
        """The filter-wide state, with ``P0`` built on first use."""
        params = self.params
        state: dict[str, Any] = self.state[params[0]]
        if "step" not in state:
            state.update(step=0, skipped=0, q=self.param_groups[0]["q"], r=self.param_groups[0]["r"])
        p0 = self.param_groups[0]["p0"]
        for bs in self._layout:
            owner = self.state[params[bs.owner]]
            if "covariance" not in owner:
                device = params[bs.owner].device
                eye = torch.eye(bs.block_size, dtype=torch.float64, device=device)
                owner["covariance"] = (p0 * eye).repeat(bs.num_blocks, 1, 1)  # (nb, k, k)
        return state

    def _covariances(self) -> list[Tensor]:
        """The covariance tensors ``(num_blocks, k, k)``, one per block set, in layout order."""
        self._filter_state()
        params = self.params
        return [self.state[params[bs.owner]]["covariance"] for bs in self._layout]

    def dense_covariance(self) -> Tensor:
        """Assemble the full ``(n, n)`` float64 ``P`` (zeros off the blocks); for tests and small models.

        Returns:
            ``P`` in the flat weight order.
        """
        n = self.num_weights
        covs = self._covariances()
        dense = torch.zeros(n, n, dtype=torch.float64, device=covs[0].device)
        for bs, cov in zip(self._layout, covs, strict=True):
            cols = self._block_columns(bs)  # (nb, k)
            for b in range(bs.num_blocks):
                dense[cols[b][:, None], cols[b][None, :]] = cov[b]
        return dense

    def _block_columns(self, bs: _BlockSet) -> Tensor:
        """Flat weight indices of every block of a set, ``(num_blocks, block_size)``."""
        parts = [torch.arange(s, s + n).reshape(bs.num_blocks, -1) for s, n in bs.segments]
        return torch.cat(parts, dim=1)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Load a state dict, keeping the covariance in float64.

        :meth:`torch.optim.Optimizer.load_state_dict` casts every floating state tensor to its parameter's
        dtype, which would round ``P`` to the weights' precision; the covariances are taken out first and put
        back in float64 on the parameter's device.

        Args:
            state_dict: As returned by :meth:`state_dict`.

        Raises:
            ValueError: If a saved covariance does not match this optimizer's block layout (a different
                ``mode`` or model).
        """
        saved_state: dict[Any, dict[str, Any]] = state_dict["state"]
        covariances = {k: v["covariance"] for k, v in saved_state.items() if "covariance" in v}
        stripped = {k: {kk: vv for kk, vv in v.items() if kk != "covariance"} for k, v in saved_state.items()}
        super().load_state_dict({**state_dict, "state": stripped})
        saved_ids = chain.from_iterable(g["params"] for g in state_dict["param_groups"])
        id_map = dict(zip(saved_ids, self.params, strict=True))
        for k, cov in covariances.items():
            param = id_map[k]
            self.state[param]["covariance"] = cov.to(device=param.device, dtype=torch.float64, copy=True)
        # The saved groups carry the mode, which may differ from the constructor's.
        self._layout = self._build_layout()
        params = self.params
        owners = {bs.owner: bs for bs in self._layout}
        for j, p in enumerate(params):
            if "covariance" not in self.state.get(p, {}):
                continue
            got = tuple(self.state[p]["covariance"].shape)
            bs_or_none = owners.get(j)
            want = (bs_or_none.num_blocks, bs_or_none.block_size, bs_or_none.block_size) if bs_or_none else None
            if got != want:
                raise ValueError(
                    f"ExtendedKalmanFilter.load_state_dict: parameter {j} has a saved covariance of shape {got}, "
                    f"but mode={self.mode!r} on these parameters needs {want}; load a checkpoint of the same "
                    "model and mode"
                )

    # ---------------------------------------------------------------------------------------------------------
    # Measurement handling

    def _flat_jacobian(self, jacobian: Tensor | Sequence[Tensor], rows: int) -> Tensor:
        """Bring the closure's Jacobian to ``(M, n)`` float64, validating its shape."""
        n = self.num_weights
        params = self.params
        if isinstance(jacobian, Tensor):
            if jacobian.numel() != rows * n or jacobian.shape[-1] != n:
                raise ValueError(
                    f"ExtendedKalmanFilter: the closure's jacobian has shape {tuple(jacobian.shape)}; expected "
                    f"({rows}, {n}) (innovation entries x weights) or (B, m, {n}) with B * m = {rows}"
                )
            flat = jacobian.reshape(rows, n)
        else:
            if len(jacobian) != len(params):
                raise ValueError(
                    f"ExtendedKalmanFilter: the closure's jacobian is a list of {len(jacobian)} tensors; "
                    f"expected one per parameter ({len(params)}), in optimizer.params order"
                )
            parts = []
            for j, (jac, p) in enumerate(zip(jacobian, params, strict=True)):
                if jac.numel() != rows * p.numel() or tuple(jac.shape[jac.dim() - p.dim() :]) != tuple(p.shape):
                    raise ValueError(
                        f"ExtendedKalmanFilter: jacobian[{j}] has shape {tuple(jac.shape)}; expected "
                        f"({rows}, *{tuple(p.shape)}) for parameter {j} of shape {tuple(p.shape)}"
                    )
                parts.append(jac.reshape(rows, -1))
            flat = torch.cat(parts, dim=1)
        return flat.detach().to(dtype=torch.float64)  # (M, n)

    def _block_jacobians(self, jac: Tensor) -> list[Tensor]:
        """Split a flat ``(M, n)`` Jacobian into per-set ``(num_blocks, k, M)`` tensors (views where possible)."""
        rows = jac.shape[0]
        out = []
        for bs in self._layout:
            parts = [jac[:, s : s + n].reshape(rows, bs.num_blocks, -1) for s, n in bs.segments]
            cat = parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)  # (M, nb, k)
            out.append(cat.permute(1, 2, 0))  # (nb, k, M)
        return out

    def _scatter(self, deltas: list[Tensor]) -> Tensor:
        """Gather per-set weight changes ``(num_blocks, k)`` into the flat ``(n,)`` vector."""
        flat = deltas[0].new_empty(self.num_weights)
        for bs, delta in zip(self._layout, deltas, strict=True):
            widths = [n // bs.num_blocks for _, n in bs.segments]
            for (s, n), part in zip(bs.segments, delta.split_with_sizes(widths, dim=-1), strict=True):
                flat[s : s + n] = part.reshape(-1)  # (nb, width) row-major = the tensor's row-major slices
        return flat

    def predictive_variance(self, jacobian: Tensor | Sequence[Tensor], include_noise: bool = True) -> Tensor:
        """Variance of each predicted output under the current weight covariance.

        ``diag(G P G^T) (+ r)``: the linearised predictive variance, for confidence bands such as
        ``y_hat +- 1.96 sqrt(var)``.

        Args:
            jacobian: ``(M, n)``, ``(B, m, n)`` or per-parameter list, as in the closure contract.
            include_noise: Add the measurement noise ``r`` the next update would use (the band of a new
                observation rather than of the mean).

        Returns:
            float64 variances, ``(M,)``, or ``(B, m)`` when ``jacobian`` is a ``(B, m, n)`` tensor.
        """
        if isinstance(jacobian, Tensor):
            lead = tuple(jacobian.shape[:-1])
            rows = math.prod(lead)
        else:
            p = self.params[0]
            rows = jacobian[0].numel() // p.numel()
            lead = (rows,)
        jac = self._flat_jacobian(jacobian, rows)  # (M, n)
        var = jac.new_zeros(rows)
        with torch.no_grad():
            for g, cov in zip(self._block_jacobians(jac), self._covariances(), strict=True):
                var += (g * (cov @ g)).sum(dim=(0, 1))  # (nb, k, M) -> (M,)
        if include_noise:
            var += self._noise()[1]
        return var.reshape(lead)

    def _noise(self) -> tuple[float, float]:
        """``(q, r)`` on the annealing schedules at the current update count."""
        step = self._filter_state()["step"]
        group = self.param_groups[0]
        q = _annealed(group["q"], group["q_min"], step, group["anneal_steps"])
        r = _annealed(group["r"], group["r_min"], step, group["anneal_steps"])
        return q, r

    # ---------------------------------------------------------------------------------------------------------
    # Step

    @torch.no_grad()
    def step(self, closure: Callable[[], Any] | None = None) -> EKFStepResult:  # type: ignore[override]
        """Run the closure and apply one (multi-stream) Kalman update.

        Args:
            closure: Returns an :class:`EKFMeasurement` (or ``(innovation, jacobian[, loss])``) at the current
                weights; called once, with gradients enabled.

        Returns:
            The step's diagnostics.

        Raises:
            ValueError: If no closure is given, or its result does not follow the contract.
        """
        if closure is None:
            raise ValueError(
                "ExtendedKalmanFilter.step needs a closure returning EKFMeasurement(innovation, jacobian); "
                "the filter has no gradients to use"
            )
        with torch.enable_grad():
            result = closure()
        if not isinstance(result, tuple) or len(result) not in (2, 3):
            raise ValueError(
                "ExtendedKalmanFilter.step: the closure must return EKFMeasurement(innovation, jacobian[, loss]) "
                f"or a tuple of 2 or 3; got {type(result).__name__}"
            )
        meas = EKFMeasurement(*result)
        xi = meas.innovation.detach().reshape(-1).to(torch.float64)  # (M,)
        rows = xi.numel()
        jac = self._flat_jacobian(meas.jacobian, rows)  # (M, n)
        state = self._filter_state()
        q, r = self._noise()
        covs = self._covariances()
        blocks = self._block_jacobians(jac)  # [(nb, k, M)]
        trace_before = _trace(covs)
        innovation_norm = torch.linalg.vector_norm(xi)

        # Nothing below writes to P or the weights until every check has passed.
        p_jac = [cov @ g for cov, g in zip(covs, blocks, strict=True)]  # [(nb, k, M)]: P G^T per block
        s = torch.eye(rows, dtype=torch.float64, device=xi.device) * r  # (M, M)
        for g, pg in zip(blocks, p_jac, strict=True):
            s += (g.mT @ pg).sum(dim=0)  # (M, M)
        chol, info = torch.linalg.cholesky_ex(s)  # S = L L^T
        z = torch.linalg.solve_triangular(chol, xi[:, None], upper=False)  # (M, 1): L^-1 xi
        # C = P G^T L^-T, per block: (nb, k, M)
        gains = [torch.linalg.solve_triangular(chol, pg.mT, upper=False).mT for pg in p_jac]
        deltas = [(c @ z).squeeze(-1) for c in gains]  # (nb, k): K xi = C L^-1 xi
        checks = [torch.isfinite(trace_before), torch.isfinite(xi).all(), torch.isfinite(jac).all(), info == 0]
        # sum(C^2) bounds every entry of C C^T, so a finite sum means a finite downdate.
        checks += [torch.isfinite(c.square().sum()) for c in gains]
        checks += [torch.isfinite(d).all() for d in deltas]
        ok = bool(torch.stack(checks).all())

        if not ok:
            state["skipped"] += 1
            warnings.warn(
                f"ExtendedKalmanFilter: skipped update {state['step'] + state['skipped']} (non-finite innovation, "
                f"Jacobian or covariance, or S not positive definite); {state['skipped']} skipped so far",
                RuntimeWarning,
                stacklevel=2,
            )
            nan = torch.tensor(float("nan"), dtype=torch.float64, device=xi.device)
            return EKFStepResult(meas.loss, innovation_norm, nan, trace_before, True, q, r, rows)

        nis = z.square().sum()
        for cov, c in zip(covs, gains, strict=True):
            _symmetric_downdate_(cov, c, state["step"])  # P -= C C^T
            if q:
                cov.diagonal(dim1=-2, dim2=-1).add_(q)  # + Q
        flat = self._scatter(deltas)  # (n,)
        offset = 0
        for p in self.params:
            p.add_(flat[offset : offset + p.numel()].view_as(p).to(p.dtype))
            offset += p.numel()
        state["step"] += 1
        state["q"] = q
        state["r"] = r
        trace_after = _trace(covs)
        return EKFStepResult(meas.loss, innovation_norm, nis, trace_after, False, q, r, rows)


def _trace(covs: Sequence[Tensor]) -> Tensor:
    """Trace of the block-diagonal ``P``, a float64 scalar tensor."""
    return torch.stack([c.diagonal(dim1=-2, dim2=-1).sum() for c in covs]).sum()


def _cumsum(values: Sequence[int]) -> Iterable[int]:
    """Running sums of ``values``."""
    total = 0
    for v in values:
        total += v
        yield total
