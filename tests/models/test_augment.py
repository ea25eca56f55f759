"""Training-time frame augmentation: one draw per window and view, none outside training."""

from __future__ import annotations

import pytest
import torch

from dlfd_lightning import CNNRegressionTask, RecurrentTask
from dlfd_lightning import constants as K
from dlfd_lightning.models.augment import FrameAugment
from dlfd_lightning.spec import DataSpec


def _frames(b: int = 6, n: int = 2, v: int = 2) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (b, n, v, 3, 24, 32), generator=g, dtype=torch.uint8)  # (B, N, V, C, H, W)
    frames[:, 1] = frames[:, 0]  # both steps of a window show the same frame ...
    frames[1] = frames[0]  # ... and the first two windows are the same
    return frames


def test_one_draw_per_window_and_view() -> None:
    torch.manual_seed(0)
    frames = _frames()
    out = FrameAugment((24, 32), shift=3, jitter=0.4)(frames)
    assert out.shape == frames.shape and out.dtype == torch.uint8
    assert torch.equal(out[:, 0], out[:, 1])  # the steps of a window move together ...
    assert not torch.equal(out[0], out[1])  # ... a fresh draw for the next window of the same frames
    assert (out != frames).float().mean() > 0.5


def test_shift_only_moves_pixels() -> None:
    torch.manual_seed(1)
    frames = _frames()
    out = FrameAugment((24, 32), shift=2)(frames)
    # a shift keeps the centre's pixel values, somewhere within 2 px: the centre patch appears in the output
    centre = frames[0, 0, 0, :, 8:16, 10:20]
    found = any(
        torch.equal(out[0, 0, 0, :, 8 + dy : 16 + dy, 10 + dx : 20 + dx], centre)
        for dy in range(-2, 3)
        for dx in range(-2, 3)
    )
    assert found


def test_nothing_to_do_and_bad_arguments() -> None:
    frames = _frames()
    none = FrameAugment((24, 32))
    assert not none.active and none(frames) is frames
    with pytest.raises(ValueError, match=r"shift >= 0 pixels and jitter in \[0, 1\), got -1 and 0.0"):
        FrameAugment((24, 32), shift=-1)
    with pytest.raises(ValueError, match=r"got 0 and 1\.5"):
        FrameAugment((24, 32), jitter=1.5)


def test_a_task_augments_training_batches_only() -> None:
    spec = DataSpec(window=2, image_size=(24, 32))
    task = CNNRegressionTask(backbone_kwargs={"widths": [4]}, spec=spec, augment_shift=3, augment_jitter=0.3)
    seen: dict[str, torch.Tensor] = {}

    def remember(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        seen["images"] = batch[K.IMAGES]
        raise StopIteration  # the step's input is all this test needs

    task.output_and_auxiliary_losses = remember  # type: ignore[method-assign]
    batch = {K.IMAGES: _frames(), K.STATE: torch.zeros(6, 2, 13)}
    torch.manual_seed(0)
    for stage in ("train", "val", "test"):
        with pytest.raises(StopIteration):
            task._shared_step(batch, stage)
        augmented = not torch.equal(seen["images"], batch[K.IMAGES])
        assert augmented == (stage == "train"), stage
    assert task.augmented(batch)[K.STATE] is batch[K.STATE]  # only the frames change
    plain = CNNRegressionTask(backbone_kwargs={"widths": [4]}, spec=spec)
    assert plain.augment is not None and not plain.augment.active and plain.augmented(batch) is batch
    assert set(task.state_dict()) == set(plain.state_dict())  # augmentation adds nothing to the checkpoint


def test_augmenting_cached_features_is_refused() -> None:
    features = DataSpec(window=2, feature_dim=6, encoder_hash="abc")
    with pytest.raises(ValueError, match=r"augment_shift=2, augment_jitter=0.0 but reads cached features"):
        RecurrentTask(spec=features, augment_shift=2)
    frames = DataSpec(window=2, image_size=(24, 32))
    task = RecurrentTask(backbone="fcnn", backbone_kwargs={"widths": [4]}, spec=frames, augment_shift=2)
    assert task.augment is not None and task.augment.active  # with frames it augments
