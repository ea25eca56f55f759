from __future__ import annotations

import numpy as np
import pytest
import torch

from dlfd_lightning.models.encoder import FrozenEncoder, ViewEncoder

VIEWS = ["p1_left", "p2_left", "p2_right"]


@pytest.mark.parametrize("shared", [True, False])
def test_encoding_the_views_together_equals_one_view_at_a_time(shared: bool) -> None:
    torch.manual_seed(0)
    encoder = ViewEncoder(len(VIEWS), 3, "fcnn", {"widths": [4, 8]}, shared=shared)
    frozen = FrozenEncoder(encoder, VIEWS, identity="test", device="cpu")
    frames = np.random.default_rng(0).integers(0, 256, (len(VIEWS), 3, 24, 32), dtype=np.uint8)  # (V, C, H, W)
    order = ["p2_right", "p1_left", "p2_left"]  # another order than training's: each view keeps its backbone
    frames_in_order = frames[[VIEWS.index(v) for v in order]]
    together = frozen.encode_views(frames_in_order, order)  # (V, F)
    one_by_one = np.concatenate([frozen(frames_in_order[i : i + 1], view) for i, view in enumerate(order)])
    np.testing.assert_allclose(together, one_by_one, rtol=1e-5, atol=1e-6)
    with torch.inference_mode():  # and both are what the encoder computes for the views in training order
        direct = encoder(torch.from_numpy(frames)[None, None])[0, 0].reshape(len(VIEWS), -1).numpy()
    np.testing.assert_allclose(together, direct[[VIEWS.index(v) for v in order]], rtol=1e-5, atol=1e-6)
    if not shared:  # one backbone per view: the views' features differ for the same frame
        same = np.repeat(frames[:1], len(VIEWS), axis=0)
        features = frozen.encode_views(same, VIEWS)
        assert not np.allclose(features[0], features[1])
