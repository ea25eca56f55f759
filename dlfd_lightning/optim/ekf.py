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
from dataclasses import replace
from itertools import chain
from typing import Any

import torch
from torch import Tensor

from dlfd_lightning.optim.blocks import BlockSet, block_columns, block_jacobians, build_layout, check_groups, scatter
from dlfd_lightning.optim.measurement import EKFMeasurement, EKFStepResult
from dlfd_lightning.optim.settings import EKFMode, EKFSettings, annealed
from dlfd_lightning.optim.update import downdate_, gains, trace

__all__ = ["EKFMeasurement", "EKFMode", "EKFSettings", "EKFStepResult", "ExtendedKalmanFilter"]


class ExtendedKalmanFilter(torch.optim.Optimizer):
    """Global or decoupled extended Kalman filter over a network's weights.

    See the module docstring for the equations, the block modes and the closure contract.

    Args:
        params: Parameters or parameter groups, as for any torch optimizer. The flat weight order is groups
            in order, parameters in order within a group, each flattened row-major.
        settings: The filter's settings (see :class:`~dlfd_lightning.optim.settings.EKFSettings`); the
            defaults when None.
        **changes: Any setting of :class:`~dlfd_lightning.optim.settings.EKFSettings` by name, replacing
            that of ``settings`` (``ExtendedKalmanFilter(params, q=0.0, q_min=0.0)``).

    Raises:
        ValueError: On invalid settings (see :class:`~dlfd_lightning.optim.settings.EKFSettings`), a group
            overriding a filter-wide setting, or (``"neuron"``) a group whose tensors do not share a leading
            size.
        TypeError: On a change that names no setting.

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
        settings: EKFSettings | None = None,
        **changes: Any,
    ) -> None:
        self.settings = replace(settings or EKFSettings(), **changes)
        """The settings the filter was made with (a loaded state dict's groups may carry others)."""
        super().__init__(params, self.settings.group_defaults())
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

    def _build_layout(self) -> list[BlockSet]:
        """Validate the groups and lay out the covariance blocks for the current mode."""
        check_groups(self.param_groups)
        return build_layout(self.param_groups, self.mode)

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
            cols = block_columns(bs)  # (nb, k)
            for b in range(bs.num_blocks):
                dense[cols[b][:, None], cols[b][None, :]] = cov[b]
        return dense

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
            for g, cov in zip(block_jacobians(self._layout, jac), self._covariances(), strict=True):
                var += (g * (cov @ g)).sum(dim=(0, 1))  # (nb, k, M) -> (M,)
        if include_noise:
            var += self._noise()[1]
        return var.reshape(lead)

    def _noise(self) -> tuple[float, float]:
        """``(q, r)`` on the annealing schedules at the current update count."""
        step = self._filter_state()["step"]
        group = self.param_groups[0]
        q = annealed(group["q"], group["q_min"], step, group["anneal_steps"])
        r = annealed(group["r"], group["r_min"], step, group["anneal_steps"])
        return q, r

    # ---------------------------------------------------------------------------------------------------------
    # Step

    @staticmethod
    def _measure(closure: Callable[[], Any] | None) -> EKFMeasurement:
        """The closure's measurement at the current weights (called once, with gradients enabled), checked."""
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
        return EKFMeasurement(*result)

    def _add_to_weights(self, flat: Tensor) -> None:
        """Add the (n,) update, in the order of :attr:`params`, to the weights."""
        offset = 0
        for p in self.params:
            p.add_(flat[offset : offset + p.numel()].view_as(p).to(p.dtype))
            offset += p.numel()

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
        meas = self._measure(closure)
        xi = meas.innovation.detach().reshape(-1).to(torch.float64)  # (M,)
        rows = xi.numel()
        jac = self._flat_jacobian(meas.jacobian, rows)  # (M, n)
        state = self._filter_state()
        q, r = self._noise()
        covs = self._covariances()
        blocks = block_jacobians(self._layout, jac)  # [(nb, k, M)]
        trace_before = trace(covs)
        innovation_norm = torch.linalg.vector_norm(xi)

        # Nothing below writes to P or the weights until every check has passed.
        update = gains(covs, blocks, xi, r)
        checks = [torch.isfinite(trace_before), torch.isfinite(xi).all(), torch.isfinite(jac).all()]
        ok = bool(torch.stack(checks + update.checks).all())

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

        nis = update.whitened.square().sum()
        downdate_(covs, update.gains, q, state["step"])  # P <- P - C C^T + Q
        self._add_to_weights(scatter(self._layout, update.deltas, self.num_weights))
        state["step"] += 1
        state["q"] = q
        state["r"] = r
        trace_after = trace(covs)
        return EKFStepResult(meas.loss, innovation_norm, nis, trace_after, False, q, r, rows)
