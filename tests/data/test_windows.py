from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dlfd_lightning.core import constants as K
from dlfd_lightning.data.dlfd.reader import read_trial
from dlfd_lightning.data.state import last_commands, robot_state, state_fields
from dlfd_lightning.data.windows import TrialSequence, WindowDataset, collate_windows


def _sequence(number: int, length: int, offset: float) -> TrialSequence:
    """A trial whose every value encodes (trial, sample), so a window's contents reveal where they came from."""
    t = np.arange(length, dtype=np.float64)
    pose = np.zeros((length, 7))
    pose[:, 3] = 1.0
    pose[:, 4] = offset + t
    frames = np.zeros((length, 3, 4, 5), dtype=np.uint8)  # (T, C, H, W)
    frames[:, 0, 0, 0] = number
    frames[:, 1, 0, 0] = np.arange(length)
    state = np.stack([np.full(length, number), t], axis=1)
    nxt = pose.copy()
    nxt[:, 4] += 0.5
    return TrialSequence(number, state, pose, nxt, [frames, frames + 100])


@pytest.fixture
def dataset() -> WindowDataset:
    seqs = [_sequence(7, 5, 1000.0), _sequence(9, 3, 2000.0)]
    return WindowDataset(seqs, np.zeros((2, 24)), window=3)


def test_every_sample_is_an_item_and_shapes(dataset: WindowDataset) -> None:
    assert len(dataset) == 8
    item = dataset[0]
    assert item[K.IMAGES].shape == (3, 2, 3, 4, 5) and item[K.IMAGES].dtype == torch.uint8
    assert item[K.STATE].shape == (3, 2) and item[K.CALIBRATION].shape == (2, 24)
    assert item[K.CURRENT_POSE].dtype == torch.float64


def test_first_steps_are_padded_with_the_first_sample(dataset: WindowDataset) -> None:
    item = dataset[0]  # trial 7, t = 0
    assert item[K.PAD_MASK].tolist() == [True, True, False]
    assert item[K.STATE][:, 1].tolist() == [0, 0, 0]
    item = dataset[1]  # t = 1
    assert item[K.PAD_MASK].tolist() == [True, False, False]
    assert item[K.IMAGES][:, 0, 1, 0, 0].tolist() == [0, 0, 1]


def test_window_ends_at_t_and_never_sees_the_future(dataset: WindowDataset) -> None:
    for i in range(len(dataset)):
        item = dataset[i]
        t = int(item[K.TIME])
        trial = int(item[K.TRIAL])
        expected = [max(t - 2 + k, 0) for k in range(3)]  # t-N+1 .. t, the first sample repeated before 0
        assert item[K.STATE][:, 1].tolist() == expected  # the last step is the labelled one ...
        assert item[K.IMAGES][:, 0, 1, 0, 0].tolist() == expected  # ... and no frame after it, nor before
        assert item[K.IMAGES][:, 1, 1, 0, 0].tolist() == [e + 100 for e in expected]  # the second view alike
        assert (item[K.IMAGES][:, :, 0, 0, 0] % 100 == trial).all() and (item[K.STATE][:, 0] == trial).all()
        assert float(item[K.NEXT_POSE][0, 4]) == float(item[K.CURRENT_POSE][4]) + 0.5
        prev = float(item[K.PREVIOUS_POSE][4])
        assert prev == float(item[K.CURRENT_POSE][4]) - (1 if t > 0 else 0)


def test_windows_never_cross_trials(dataset: WindowDataset) -> None:
    for i in range(len(dataset)):
        item = dataset[i]
        trial = int(item[K.TRIAL])
        assert (item[K.STATE][:, 0] == trial).all()
        assert (item[K.IMAGES][:, 0, 0, 0, 0] == trial).all()
    first_of_second = dataset[5]
    assert int(first_of_second[K.TRIAL]) == 9 and int(first_of_second[K.TIME]) == 0
    assert first_of_second[K.PAD_MASK].tolist() == [True, True, False]


def test_last_step_of_a_trial(dataset: WindowDataset) -> None:
    item = dataset[4]
    assert int(item[K.TIME]) == 4 and item[K.STATE][:, 1].tolist() == [2, 3, 4]
    assert not item[K.PAD_MASK].any()


def test_a_batch_fetch_equals_single_fetches(dataset: WindowDataset) -> None:
    batch = collate_windows(dataset.__getitems__([6, 0, 3]))
    singles = collate_windows([dataset[6], dataset[0], dataset[3]])
    assert batch.keys() == singles.keys()
    for key in batch:
        assert torch.equal(batch[key], singles[key]), key


def test_views_keep_their_order(dataset: WindowDataset) -> None:
    images = dataset[3][K.IMAGES]
    assert (images[:, 1] == images[:, 0] + 100).all()


def test_stride_and_blank_images() -> None:
    seqs = [_sequence(1, 10, 0.0)]
    thinned = WindowDataset(seqs, np.zeros((2, 24)), window=2, sample_stride=4)
    assert [int(thinned[i][K.TIME]) for i in range(len(thinned))] == [0, 4, 8]
    blank = WindowDataset(seqs, np.zeros((2, 24)), window=2, blank_images=True)
    assert blank[3][K.IMAGES].abs().sum() == 0 and blank[3][K.STATE].abs().sum() > 0


def test_feature_arrays_are_served_as_they_are() -> None:
    seq = _sequence(1, 4, 0.0)
    feats = [np.random.default_rng(0).normal(size=(4, 8)).astype(np.float32) for _ in range(2)]
    seq = TrialSequence(1, seq.state, seq.current_pose, seq.next_pose, feats)
    item = WindowDataset([seq], np.zeros((2, 24)), window=2)[3]
    assert item[K.IMAGES].shape == (2, 2, 8)
    np.testing.assert_array_equal(item[K.IMAGES][1, 0].numpy(), feats[0][3])


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="window must be >= 1 step, got 0"):
        WindowDataset([_sequence(1, 3, 0.0)], np.zeros((2, 24)), window=0)
    with pytest.raises(ValueError, match="sample_stride must be >= 1, got 0"):
        WindowDataset([_sequence(1, 3, 0.0)], np.zeros((2, 24)), sample_stride=0)
    seq = _sequence(1, 3, 0.0)
    with pytest.raises(ValueError, match=r"trial 1: per-sample arrays have unequal lengths \[2, 3\]"):
        TrialSequence(1, seq.state[:2], seq.current_pose, seq.next_pose, seq.frames)
    with pytest.raises(ValueError, match=r"trial 1: cross must be \(T, 2, 2\) for 2 views, got \(3, 3, 2\)"):
        TrialSequence(1, seq.state, seq.current_pose, seq.next_pose, seq.frames, cross=np.zeros((3, 3, 2)))
    with pytest.raises(ValueError, match=r"trial 1: cross must be \(T, 2, 2\) for 2 views, got \(3, 2, 3\)"):
        TrialSequence(1, seq.state, seq.current_pose, seq.next_pose, seq.frames, cross=np.zeros((3, 2, 3)))
    with pytest.raises(ValueError, match=r"unequal lengths \[3, 4\]"):
        TrialSequence(1, seq.state, seq.current_pose, seq.next_pose, seq.frames, cross=np.zeros((4, 2, 2)))
    TrialSequence(1, seq.state, seq.current_pose, seq.next_pose, seq.frames, cross=np.zeros((3, 2, 2)))


def test_batches_have_the_documented_dtypes_and_serve_the_cross_of_t() -> None:
    seq = _sequence(4, 6, 0.0)
    cross = np.arange(6 * 2 * 2, dtype=np.float64).reshape(6, 2, 2)  # (T, V, 2), a value per sample
    seqs = [TrialSequence(4, seq.state, seq.current_pose, seq.next_pose, seq.frames, cross=cross)]
    dataset = WindowDataset(seqs, np.ones((2, 24)))  # the default window is 1 step
    batch = dataset.__getitems__([5, 2])
    assert batch[K.IMAGES].shape[:3] == (2, 1, 2) and batch[K.PAD_MASK].shape == (2, 1)
    assert batch[K.STATE].dtype == batch[K.CALIBRATION].dtype == batch[K.CROSS].dtype == torch.float32
    for key in (K.CURRENT_POSE, K.PREVIOUS_POSE, K.LAST_COMMAND, K.NEXT_POSE):
        assert batch[key].dtype == torch.float64  # hundredths of a mm would drown in float32 at 100 mm
    assert batch[K.NEXT_POSE].shape == (2, 1, 7) and batch[K.TARGET_MASK].dtype == torch.bool  # horizon 1
    assert batch[K.TIME].dtype == batch[K.TRIAL].dtype == torch.int64
    np.testing.assert_array_equal(batch[K.CROSS].numpy(), cross[[5, 2]])  # the cross at t, not later
    one = collate_windows([dataset[3]])  # the per-item path of a DataLoader without __getitems__
    assert one[K.TIME].tolist() == [3] and one[K.CROSS].shape == (1, 2, 2)


# Properties over random trials, windows and strides ----------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 12), min_size=1, max_size=4),
    window=st.integers(1, 6),
    stride=st.integers(1, 4),
    horizon=st.integers(1, 5),
    data=st.data(),
)
def test_every_window_is_the_past_of_its_own_trial(
    lengths: list[int], window: int, stride: int, horizon: int, data: st.DataObject
) -> None:
    seqs = [_sequence(number, n, 1000.0 * number) for number, n in enumerate(lengths, start=1)]
    dataset = WindowDataset(seqs, np.zeros((2, 24)), window=window, sample_stride=stride, horizon=horizon)
    # every stride-th sample of every trial is an item, once
    assert len(dataset) == sum(-(-n // stride) for n in lengths)
    items = data.draw(st.lists(st.integers(0, len(dataset) - 1), min_size=1, max_size=8))
    batch = dataset.__getitems__(items)
    for row in range(len(items)):
        trial, t = int(batch[K.TRIAL][row]), int(batch[K.TIME][row])
        assert t % stride == 0 and 0 <= t < lengths[trial - 1]
        wanted = np.arange(t - window + 1, t + 1)  # t-N+1 .. t
        pad = wanted < 0
        assert batch[K.PAD_MASK][row].numpy().tolist() == pad.tolist()  # padding exactly before the trial
        served = np.maximum(wanted, 0)  # padded steps repeat the trial's first sample
        images = batch[K.IMAGES][row].long().numpy()  # (N, V, C, H, W)
        assert (images[:, :, 0, 0, 0] % 100 == trial).all()  # never another trial's frame
        assert images[:, 0, 1, 0, 0].tolist() == served.tolist()  # never a frame after t
        assert batch[K.STATE][row][:, 1].numpy().tolist() == served.tolist()  # nor a state after t
        base = 1000.0 * trial
        assert float(batch[K.CURRENT_POSE][row][4]) == base + t  # the pose of t ...
        # ... the command sent before t (at t = 0 none was: the pose at 0), never the command of t
        assert float(batch[K.LAST_COMMAND][row][4]) == (base + t - 1 + 0.5 if t > 0 else base)
        ahead = np.arange(t, t + horizon)  # the labels are the commands of t .. t+H-1 ...
        exists = ahead < lengths[trial - 1]
        assert batch[K.TARGET_MASK][row].numpy().tolist() == exists.tolist()  # ... masked past the trial's end
        served_ahead = np.minimum(ahead, lengths[trial - 1] - 1)  # where the last label is repeated
        assert batch[K.NEXT_POSE][row][:, 4].numpy().tolist() == (base + served_ahead + 0.5).tolist()


@pytest.mark.parametrize("arm1", [False, True])
@pytest.mark.parametrize("velocity", [False, True])
@pytest.mark.parametrize(("history", "progress"), [(0, False), (2, True)])
def test_robot_state_is_laid_out_as_its_fields_say(
    tiny_root: Path, arm1: bool, velocity: bool, history: int, progress: bool
) -> None:
    trial = read_trial(tiny_root, 2)
    fields = state_fields(arm1, velocity, history, progress)
    state = robot_state(trial, fields)  # (T, D)
    assert state.shape == (trial.num_samples, sum(size for _, size in fields))
    pose, command = trial.arm2_pose, trial.arm2_next
    before = np.concatenate([pose[:1], pose[:1], command])  # f extended back in time: the first pose
    expected = {
        "arm2_pose": pose,
        "arm2_joints": trial.arm2_joints,
        "arm2_velocity": np.concatenate([np.zeros((1, 7)), pose[1:] - pose[:-1]]),  # the step into t
        # f[t-1] - d[t], then f[t-2] - d[t]: written out by hand from the padded command sequence
        "arm2_command_offsets": np.concatenate([before[1:-1] - pose, before[:-2] - pose], axis=1),
        "arm1_pose": trial.arm1_pose,
        "arm1_joints": trial.arm1_joints,
        "arm2_displacement": pose - pose[0],
        "arm1_displacement": trial.arm1_pose - trial.arm1_pose[0],
        "elapsed_samples": np.arange(trial.num_samples)[:, None],
    }
    names = [name for name, _ in fields]
    assert names == (
        ["arm2_pose", "arm2_joints"]
        + ["arm2_velocity"] * velocity
        + ["arm2_command_offsets"] * bool(history)
        + ["arm1_pose", "arm1_joints"] * arm1
        + ["arm2_displacement", "arm1_displacement", "elapsed_samples"] * progress
    )
    start = 0
    for name, size in fields:
        assert size == expected[name].shape[1], name
        np.testing.assert_array_equal(state[:, start : start + size], expected[name], err_msg=name)
        start += size
    # the streaming policy's rows: the window's samples alone give the same values as the whole trial's
    rows = np.array([0, 0, 1, 2, trial.num_samples - 1])
    np.testing.assert_array_equal(robot_state(trial, fields, rows=rows), state[rows])


def test_no_input_of_window_t_sees_a_command_from_t_on(tiny_root: Path) -> None:
    trial = read_trial(tiny_root, 2)
    frames = [np.arange(trial.num_samples, dtype=np.float32)[:, None]]  # (T, 1): one feature, the sample index

    def items(command: np.ndarray) -> dict[str, torch.Tensor]:
        changed = dataclasses.replace(trial, arm2_next=command)
        fields = state_fields(include_velocity=True, command_history=3, include_progress=True)
        state = robot_state(changed, fields)
        sequence = TrialSequence(2, state, changed.arm2_pose, command, frames)
        return WindowDataset([sequence], np.zeros((1, 24)), window=4, horizon=3).__getitems__(range(trial.num_samples))

    original = items(trial.arm2_next)
    for t in (0, 1, 5, trial.num_samples - 1):
        command = trial.arm2_next.copy()
        command[t:, 4:] += 50.0  # every command from t on moves by 5 cm
        changed = items(command)
        for key in (K.IMAGES, K.STATE, K.CURRENT_POSE, K.PREVIOUS_POSE, K.LAST_COMMAND, K.PAD_MASK):
            for u in range(t + 1):  # windows up to t: no input changes ...
                assert torch.equal(changed[key][u], original[key][u]), (key, t, u)
        assert not torch.equal(changed[K.NEXT_POSE][t], original[K.NEXT_POSE][t])  # ... only the labels do
        if t + 1 < trial.num_samples:  # the window after t does see the command of t
            assert not torch.equal(changed[K.LAST_COMMAND][t + 1], original[K.LAST_COMMAND][t + 1])
            assert not torch.equal(changed[K.STATE][t + 1], original[K.STATE][t + 1])


def test_bad_horizon_and_history() -> None:
    with pytest.raises(ValueError, match="horizon must be >= 1 step, got 0"):
        WindowDataset([_sequence(1, 3, 0.0)], np.zeros((2, 24)), horizon=0)
    with pytest.raises(ValueError, match="command_history must be >= 0 commands, got -1"):
        state_fields(command_history=-1)
    with pytest.raises(ValueError, match=r"^the robot state is empty: keep include_pose or add another state field$"):
        state_fields(include_pose=False)
    relative = state_fields(include_velocity=True, include_pose=False)
    assert relative == (("arm2_velocity", 7),)


def test_last_commands_and_the_default_state_by_hand(tiny_root: Path) -> None:
    pose = np.arange(3 * 7, dtype=np.float64).reshape(3, 7)
    command = pose + 100.0
    sent = last_commands(pose, command)  # (T, 7): nothing was sent before t = 0, then f[t-1]
    np.testing.assert_array_equal(sent, np.stack([pose[0], command[0], command[1]]))
    trial = read_trial(tiny_root, 2)
    default = robot_state(trial)  # Arm 2's pose and joints, nothing else
    np.testing.assert_array_equal(default, np.concatenate([trial.arm2_pose, trial.arm2_joints], axis=1))
    relative = robot_state(trial, state_fields(include_velocity=True, include_pose=False))  # the step alone
    np.testing.assert_array_equal(relative[1:], np.diff(trial.arm2_pose, axis=0))
    with pytest.raises(ValueError, match=r"unknown state field\(s\) \['arm3_pose'\]; known: \['arm2_pose'"):
        robot_state(trial, (("arm3_pose", 7),))
