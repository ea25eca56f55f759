from __future__ import annotations

import torch

from dlfd_lightning.models.fusion import Fusion
from dlfd_lightning.models.heads import RecurrentHead


def test_fusion_branches_can_be_dropped() -> None:
    full = Fusion(image_in=10, state_in=13, calibration_in=48)
    images_only = Fusion(image_in=10, state_in=13, calibration_in=48, state_features=0, calibration_features=0)
    image, state, calib = torch.randn(2, 3, 10), torch.randn(2, 3, 13), torch.randn(2, 2, 24)
    assert full(image, state, calib).shape == (2, 3, full.out_features) and full.out_features == 80
    out = images_only(image, state, calib)
    assert out.shape == (2, 3, 30)
    torch.testing.assert_close(out, images_only(image, torch.zeros_like(state), calib))


def test_recurrent_heads_ignore_padded_steps() -> None:
    torch.manual_seed(0)
    x = torch.randn(3, 4, 10)
    pad = torch.zeros(3, 4, dtype=torch.bool)
    pad[0, :2] = True
    for kind in ("lstm", "gru", "rnn"):
        head = RecurrentHead(kind, 10, hidden=(12, 8), dense=(6,))
        out = head(x, pad)
        # a window whose first two steps are padding equals its unpadded two-step suffix
        torch.testing.assert_close(out[0], head(x[:1, 2:], pad[:1, 2:])[0])
        # and the unpadded windows of the batch are untouched by the step-wise path
        torch.testing.assert_close(out[1:], head(x[1:], pad[1:]))
