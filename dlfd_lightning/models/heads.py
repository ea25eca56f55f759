"""CAG heads: from a window of fused per-step vectors to the 7 outputs."""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from dlfd_lightning.core.constants import POSE_DIM
from dlfd_lightning.models.fusion import mlp


class DenseHead(nn.Module):
    """Feed-forward head over the whole window flattened (the paper's dense 80 -> 20 -> 7 for N = 1).

    Args:
        in_features: length L of a fused per-step vector.
        window: steps N per window.
        hidden: widths of the hidden layers.
        out_features: outputs (H * 7: the standardised residual of H poses).
    """

    def __init__(
        self, in_features: int, window: int, hidden: Sequence[int] = (20,), out_features: int = POSE_DIM
    ) -> None:
        super().__init__()
        self.net = mlp([in_features * window, *hidden, out_features], final_activation=False)

    def forward(self, x: Tensor, pad_mask: Tensor) -> Tensor:
        """(B, N, L), (B, N) bool -> (B, out_features). Padded steps are zeroed, so they carry no signal."""
        x = x.masked_fill(pad_mask[..., None], 0.0)
        return self.net(x.flatten(1))


RNN_TYPES = {"lstm": nn.LSTM, "gru": nn.GRU, "rnn": nn.RNN}


class RecurrentHead(nn.Module):
    """LSTM, GRU or simple-RNN head over the window, then dense layers from the last step.

    The paper's released heads: two recurrent layers of 150 and 100 units, then dense 50, 40, 7. The hidden
    state starts at zero for every window and stays unchanged over padded steps (those before the trial's
    first sample), so a padded window gives the same output as its unpadded suffix.

    Args:
        kind: ``lstm``, ``gru`` or ``rnn``.
        in_features: length L of a fused per-step vector.
        hidden: units of each recurrent layer.
        dense: hidden widths of the dense layers after the last recurrent step.
        out_features: outputs (H * 7: the standardised residual of H poses).
    """

    def __init__(
        self,
        kind: str,
        in_features: int,
        hidden: Sequence[int] = (150, 100),
        dense: Sequence[int] = (50, 40),
        out_features: int = POSE_DIM,
    ) -> None:
        super().__init__()
        if kind not in RNN_TYPES:
            raise ValueError(f"recurrent head kind must be one of {sorted(RNN_TYPES)}, got {kind!r}")
        if not hidden:
            raise ValueError("a recurrent head needs at least one recurrent layer (hidden must not be empty)")
        self.kind = kind
        sizes = [in_features, *hidden]
        # one module per layer: the layers may have different widths
        self.layers = nn.ModuleList(
            RNN_TYPES[kind](n_in, n_out, batch_first=True) for n_in, n_out in itertools.pairwise(sizes)
        )
        self.dense = mlp([hidden[-1], *dense, out_features], final_activation=False)

    def forward(self, x: Tensor, pad_mask: Tensor) -> Tensor:
        """(B, N, L), (B, N) bool -> (B, out_features)."""
        for layer in self.layers:
            x = self._run_layer(layer, x, pad_mask)  # type: ignore[arg-type]  # (B, N, H)
        return self.dense(x[:, -1])

    def _run_layer(self, layer: nn.RNNBase, x: Tensor, pad_mask: Tensor) -> Tensor:
        # the common case: one fused call over the whole window; an exported graph cannot branch on the data,
        # so it always takes the masked loop below (the same outputs when nothing is padded)
        if not torch.compiler.is_exporting() and not pad_mask.any():
            return layer(x)[0]
        b, n, _ = x.shape
        h = x.new_zeros(1, b, layer.hidden_size)
        state: Tensor | tuple[Tensor, Tensor] = (h, h.clone()) if self.kind == "lstm" else h
        outputs = []
        for t in range(n):
            out, new_state = layer(x[:, t : t + 1], state)  # (B, 1, H)
            keep = pad_mask[:, t].view(1, b, 1)  # padded step: the state does not move
            if isinstance(new_state, tuple):
                state = tuple(torch.where(keep, old, new) for old, new in zip(state, new_state, strict=True))  # type: ignore[assignment]
            else:
                state = torch.where(keep, state, new_state)  # type: ignore[arg-type]
            outputs.append(torch.where(keep.view(b, 1, 1), torch.zeros_like(out), out))
        return torch.cat(outputs, dim=1)


def zero_output_layer(module: nn.Module) -> nn.Linear:
    """Zero the weight and bias of the last :class:`~torch.nn.Linear` registered in ``module`` (its output layer).

    A model whose output is a correction to a baseline then starts as that baseline, exactly; the layers
    before it keep their random initialisation, so gradients reach them once the output layer moves.

    Returns:
        The layer zeroed.

    Raises:
        ValueError: If ``module`` has no linear layer.
    """
    linears = [m for m in module.modules() if isinstance(m, nn.Linear)]
    if not linears:
        raise ValueError(f"{type(module).__name__} has no nn.Linear output layer to start at zero")
    with torch.no_grad():
        linears[-1].weight.zero_()
        linears[-1].bias.zero_()
    return linears[-1]
