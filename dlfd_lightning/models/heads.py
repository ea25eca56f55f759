"""CAG heads: from a window of fused per-step vectors to the 7 outputs."""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from dlfd_lightning.constants import POSE_DIM
from dlfd_lightning.models.fusion import mlp


class DenseHead(nn.Module):
    """Feed-forward head over the whole window flattened (the paper's dense 80 -> 20 -> 7 for N = 1).

    Args:
        in_features: length L of a fused per-step vector.
        window: steps N per window.
        hidden: widths of the hidden layers.
        out_features: outputs (7: the pose delta).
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
