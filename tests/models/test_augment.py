"""Training-time augmentation: frames (a draw per window and view), commands (an offset per window), training only."""

from __future__ import annotations

import pytest
import torch

from dlfd_lightning import CNNRegressionTask, RecurrentTask
from dlfd_lightning.core import constants as K
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.data.state import state_fields
from dlfd_lightning.models.augment import FrameAugment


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
    task = CNNRegressionTask(encoder={"kwargs": {"widths": [4]}}, spec=spec, augment={"shift": 3, "jitter": 0.3})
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
    plain = CNNRegressionTask(encoder={"kwargs": {"widths": [4]}}, spec=spec)
    assert plain.augment is not None and not plain.augment.active and plain.augmented(batch) is batch
    assert set(task.state_dict()) == set(plain.state_dict())  # augmentation adds nothing to the checkpoint


def test_augmenting_cached_features_is_refused() -> None:
    features = DataSpec(window=2, feature_dim=6, encoder_hash="abc")
    with pytest.raises(ValueError, match=r"augment.shift=2, augment.jitter=0.0 but reads cached features"):
        RecurrentTask(spec=features, augment={"shift": 2})
    frames = DataSpec(window=2, image_size=(24, 32))
    task = RecurrentTask(encoder={"backbone": "fcnn", "kwargs": {"widths": [4]}}, spec=frames, augment={"shift": 2})
    assert task.augment is not None and task.augment.active  # with frames it augments


def _command_batch(b: int = 5, n: int = 3, h: int = 4) -> tuple[DataSpec, dict[str, torch.Tensor]]:
    """A spec of cached features whose state holds Arm 2's velocity and its last 2 commands, and a batch of it."""
    fields = state_fields(include_velocity=True, command_history=2, include_pose=False)  # 7 + 14
    spec = DataSpec(window=n, feature_dim=6, encoder_hash="abc", horizon=h, state_fields=fields)
    g = torch.Generator().manual_seed(0)

    def poses(*shape: int) -> torch.Tensor:
        pose = torch.randn(*shape, 7, generator=g, dtype=torch.float64)
        pose[..., :4] /= pose[..., :4].norm(dim=-1, keepdim=True)
        return pose

    batch = {
        K.IMAGES: torch.randn(b, n, 1, 6, generator=g),
        K.STATE: torch.randn(b, n, spec.state_dim, generator=g),
        K.CURRENT_POSE: poses(b),
        K.PREVIOUS_POSE: poses(b),
        K.LAST_COMMAND: poses(b),
        K.NEXT_POSE: poses(b, h),
    }
    return spec, batch


def test_a_command_offset_moves_every_command_and_label_together() -> None:
    spec, batch = _command_batch()
    task = RecurrentTask(head="dense", dense=[8], spec=spec, augment={"command_offset": 0.1})
    torch.manual_seed(0)
    out = task.augmented(batch)
    shift = out[K.LAST_COMMAND] - batch[K.LAST_COMMAND]  # (B, 7)
    assert torch.all(shift[:, :4] == 0) and torch.all(shift[:, 4:].abs() > 0)  # positions only
    assert len({round(float(v), 9) for v in shift[:, 4]}) == 5  # a draw per window
    state_shift = (out[K.STATE] - batch[K.STATE]).double()  # (B, N, 21)
    assert torch.all(state_shift[..., :7] == 0)  # the velocity is measured, not commanded
    for k in range(2):  # both command offsets, at every step of the window, by the last command's shift
        offset = state_shift[..., 7 + 7 * k : 14 + 7 * k]  # (B, N, 7)
        torch.testing.assert_close(offset, shift[:, None].expand_as(offset), rtol=0, atol=1e-6)
    # the labels move with the commands: the correction to the last-command baseline is what it was
    torch.testing.assert_close(out[K.NEXT_POSE] - task.reference(out), batch[K.NEXT_POSE] - task.reference(batch))
    assert not torch.equal(out[K.NEXT_POSE], batch[K.NEXT_POSE])
    assert torch.equal(out[K.IMAGES], batch[K.IMAGES]) and out[K.CURRENT_POSE] is batch[K.CURRENT_POSE]
    assert RecurrentTask(head="dense", dense=[8], spec=spec).augmented(batch) is batch  # 0: nothing to do


def test_a_command_offset_needs_commands_in_the_state() -> None:
    spec, _ = _command_batch()
    with pytest.raises(ValueError, match=r"augment.command_offset must be >= 0 mm, got -0.1"):
        RecurrentTask(head="dense", spec=spec, augment={"command_offset": -0.1})
    plain = DataSpec(window=2, feature_dim=6, encoder_hash="abc")
    with pytest.raises(ValueError, match=r"the state has none \(\['arm2_pose', 'arm2_joints'\]\)"):
        RecurrentTask(head="dense", spec=plain, augment={"command_offset": 0.1})
