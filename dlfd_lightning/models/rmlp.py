"""Self-recurrent multilayer perceptron (RMLP), the network trained by the extended Kalman filter.

Every hidden neuron feeds its own previous output back to itself through one weight,
``h_t = act(W x_t + u * h_{t-1} + b)`` with ``u`` a per-neuron vector (no full recurrent matrix: this keeps
the weight count, and so the Kalman filter's ``n x n`` covariance, small). The network runs over a window of
``N`` steps from a zero hidden state and a linear output layer reads the last step.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any, Literal, cast, get_args

import torch
from torch import Tensor, nn

Activation = Literal["tanh", "sigmoid", "relu"]

_ACTIVATIONS = {"tanh": torch.tanh, "sigmoid": torch.sigmoid, "relu": torch.relu}


class SelfRecurrentLayer(nn.Module):
    """One layer of self-recurrent neurons: ``h_t = act(W x_t + u * h_{t-1} + b)``.

    Args:
        in_features: Size of each step's input.
        out_features: Number of neurons.
        activation: Nonlinearity applied to each neuron.

    Attributes:
        linear: The input weights ``W`` and bias ``b``.
        recurrent_weight: ``u``, shape ``(out_features,)``, initialised uniformly in ``[-0.5, 0.5]`` so that
            with a bounded activation the recurrence starts contractive.
    """

    def __init__(self, in_features: int, out_features: int, activation: Activation = "tanh") -> None:
        super().__init__()
        self.linear = nn.Linear(in_features, out_features)
        self.recurrent_weight = nn.Parameter(torch.empty(out_features))
        self.activation = activation
        self._act = _ACTIVATIONS[activation]
        nn.init.uniform_(self.recurrent_weight, -0.5, 0.5)

    def forward(self, x: Tensor, pad_mask: Tensor | None = None) -> Tensor:
        """Run the layer over a window.

        Args:
            x: ``(B, N, F)`` inputs.
            pad_mask: ``(B, N)`` bool, True at padded steps, where the hidden state is carried over unchanged.

        Returns:
            ``(B, N, H)`` hidden states after each step.
        """
        drive = self.linear(x)  # (B, N, H): all steps' input projections in one matmul
        h = drive.new_zeros(drive.shape[0], drive.shape[2])  # (B, H), zero for every window
        states = []
        for t in range(drive.shape[1]):
            new = self._act(drive[:, t] + self.recurrent_weight * h)  # (B, H)
            # where() rather than arithmetic masking: a padded step leaves h bit-for-bit unchanged.
            h = new if pad_mask is None else torch.where(pad_mask[:, t, None], h, new)
            states.append(h)
        return torch.stack(states, dim=1)  # (B, N, H)

    def extra_repr(self) -> str:
        """Show the activation next to the submodules."""
        return f"activation={self.activation!r}"


class RecurrentMLP(nn.Module):
    """Self-recurrent MLP over a window, with a linear output layer on the last step.

    Args:
        in_features: Features per step (80 in the paper's feature-cache setting).
        hidden_sizes: Neurons per self-recurrent hidden layer, input side first.
        out_features: Outputs ``m`` (7: the pose delta).
        activation: Hidden nonlinearity.

    Raises:
        ValueError: On a non-positive size, an empty ``hidden_sizes`` or an unknown activation.

    Example:
        >>> model = RecurrentMLP(in_features=80, hidden_sizes=(20,), out_features=7)
        >>> model(torch.randn(2, 4, 80)).shape
        torch.Size([2, 7])
    """

    def __init__(
        self,
        in_features: int = 80,
        hidden_sizes: Sequence[int] = (20,),
        out_features: int = 7,
        activation: Activation = "tanh",
    ) -> None:
        super().__init__()
        hidden = list(hidden_sizes)
        sizes = {"in_features": in_features, "out_features": out_features}
        for name, size in sizes.items():
            if size < 1:
                raise ValueError(f"RecurrentMLP: {name} must be >= 1, got {size}")
        if not hidden or min(hidden) < 1:
            raise ValueError(f"RecurrentMLP: hidden_sizes must be a non-empty list of sizes >= 1, got {hidden_sizes!r}")
        if activation not in get_args(Activation):
            raise ValueError(f"RecurrentMLP: activation must be one of {get_args(Activation)}, got {activation!r}")
        self.in_features = in_features
        self.out_features = out_features
        widths = [in_features, *hidden]
        self.hidden = nn.ModuleList(SelfRecurrentLayer(a, b, activation) for a, b in itertools.pairwise(widths))
        self.output = nn.Linear(widths[-1], out_features)

    def forward(self, x: Tensor, pad_mask: Tensor | None = None) -> Tensor:
        """Predict from a window.

        Args:
            x: ``(B, N, F)`` inputs, oldest step first.
            pad_mask: ``(B, N)`` bool, True where the step is padding (before a trial's first sample). Padded
                steps are skipped: the hidden state is unchanged over them, so a window with ``k`` padded
                leading steps gives the output of its ``N - k`` real steps.

        Returns:
            ``(B, m)`` outputs after the last step.

        Raises:
            ValueError: If ``x`` or ``pad_mask`` has the wrong shape or dtype.
        """
        if x.dim() != 3 or x.shape[-1] != self.in_features:
            raise ValueError(
                f"RecurrentMLP: x must be (B, N, {self.in_features}) (batch, window, features), got {tuple(x.shape)}"
            )
        if pad_mask is not None:
            if pad_mask.dtype != torch.bool or tuple(pad_mask.shape) != tuple(x.shape[:2]):
                raise ValueError(
                    f"RecurrentMLP: pad_mask must be a bool tensor of shape {tuple(x.shape[:2])} (B, N), "
                    f"got {pad_mask.dtype} {tuple(pad_mask.shape)}"
                )
            # Zero padded inputs: the hidden state ignores them anyway, but NaN or garbage there would still
            # reach gradients and Jacobians through the unselected branch of where().
            x = x.masked_fill(pad_mask[..., None], 0.0)  # (B, N, F)
        h = x
        for layer in self.hidden:
            h = layer(h, pad_mask)  # (B, N, H)
        out: Tensor = self.output(h[:, -1])  # (B, m)
        return out

    def weight_jacobian(self, x: Tensor, pad_mask: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """The outputs and their per-sample Jacobians with respect to every weight, from one forward pass.

        Backpropagation through time written out in tensor operations, every output at once.

        The columns are the weights in :meth:`layer_param_groups` order, each flattened row-major (the
        Kalman filter's order). It equals :func:`~dlfd_lightning.models.jacobian.batched_jacobian` of this
        module, but needs no ``torch.func`` transform, so the band's Jacobian can be traced into an exported
        graph (an exporter cannot trace ``jacrev`` under ``vmap``), and it runs as one pass over the window.

        Args:
            x: ``(B, N, F)`` inputs, as :meth:`forward`.
            pad_mask: ``(B, N)`` bool, as :meth:`forward`.

        Returns:
            ``(outputs, jacobian)``: ``(B, m)`` (:meth:`forward`'s) and ``(B, m, n)``.
        """
        b, n, _ = x.shape
        m = self.out_features
        keep = x.new_ones(b, n, dtype=torch.bool) if pad_mask is None else ~pad_mask  # (B, N): real steps
        inputs: list[Tensor] = []  # per layer: (B, N, F_l) its inputs
        states: list[Tensor] = []  # per layer: (B, N, H_l) its hidden states
        h_in = x if pad_mask is None else x.masked_fill(pad_mask[..., None], 0.0)
        for layer in self.hidden:
            inputs.append(h_in)
            h_in = layer(h_in, pad_mask)
            states.append(h_in)
        last = states[-1][:, -1]  # (B, H_L)
        eye = torch.eye(m, dtype=x.dtype, device=x.device).expand(b, m, m)  # (B, m, m): d y_i / d b_out
        columns = [(eye[..., None] * last[:, None, None, :]).reshape(b, m, -1), eye]  # W_out (B, m, m*H_L), b_out
        # the adjoint of each hidden state of the top layer: only its last step feeds the output
        outside = x.new_zeros(b, n, m, last.shape[-1])  # (B, N, m, H_L)
        outside[:, -1] = self.output.weight  # (m, H_L)
        for layer, layer_in, h in zip(reversed(self.hidden), reversed(inputs), reversed(states), strict=True):
            layer = cast(SelfRecurrentLayer, layer)
            g = x.new_zeros(b, m, h.shape[-1])  # (B, m, H): the adjoint of h_t carried back in time
            deltas = []  # per step, newest first: (B, m, H) the adjoint of the pre-activation a_t
            for t in range(n - 1, -1, -1):
                g = g + outside[:, t]
                real = keep[:, t, None, None]  # (B, 1, 1): a padded step passes h_{t-1} on unchanged
                delta = torch.where(real, g * self._derivative(h[:, t])[:, None], 0.0)  # (B, m, H)
                deltas.append(delta)
                g = torch.where(real, delta * layer.recurrent_weight, g)
            delta_all = torch.stack(deltas[::-1], dim=1)  # (B, N, m, H), oldest step first
            previous = torch.cat([torch.zeros_like(h[:, :1]), h[:, :-1]], dim=1)  # (B, N, H): h_{t-1}, 0 at t = 0
            d_weight = torch.einsum("btmh,btf->bmhf", delta_all, layer_in)  # (B, m, H, F)
            d_bias = delta_all.sum(dim=1)  # (B, m, H)
            d_recurrent = torch.einsum("btmh,bth->bmh", delta_all, previous)  # (B, m, H)
            below = delta_all @ layer.linear.weight  # (B, N, m, F): the adjoint of this layer's inputs
            columns[:0] = [d_weight.reshape(b, m, -1), d_bias, d_recurrent]
            outside = below
        return self.output(last), torch.cat(columns, dim=-1)  # (B, m), (B, m, n)

    def _derivative(self, h: Tensor) -> Tensor:
        """The activation's derivative at each neuron, from its output ``h = act(a)``."""
        activation = cast(SelfRecurrentLayer, self.hidden[0]).activation
        if activation == "tanh":
            return 1 - h * h
        if activation == "sigmoid":
            return h * (1 - h)
        return (h > 0).to(h.dtype)  # relu

    def layer_param_groups(self) -> list[dict[str, Any]]:
        """One parameter group per layer, each tensor's dim 0 indexing the layer's neurons.

        With :class:`~dlfd_lightning.optim.ekf.ExtendedKalmanFilter` ``mode="neuron"`` this gives the
        node-decoupled EKF (one covariance block per neuron: its input weights, bias and self-recurrent weight),
        and with ``mode="group"`` the layer-decoupled EKF.

        Returns:
            ``[{"params": [W, b, u]}, ..., {"params": [W_out, b_out]}]``.
        """
        groups: list[dict[str, Any]] = [
            {"params": [layer.linear.weight, layer.linear.bias, layer.recurrent_weight]}
            for layer in cast(Sequence[SelfRecurrentLayer], self.hidden)
        ]
        groups.append({"params": [self.output.weight, self.output.bias]})
        return groups
