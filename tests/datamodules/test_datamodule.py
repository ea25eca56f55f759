from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import make_datamodule

from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.data.dlfd.reader import available_trials
from dlfd_lightning.data.synthetic.dataset import GENERATOR_FILE, GENERATOR_VERSION, generator_version
from dlfd_lightning.datamodules.dlfd import DLfDDataModule, split_trials
from dlfd_lightning.datamodules.synthetic_root import DEFAULT_SYNTHETIC_ROOT


def _dm(root: Path, tmp_path: Path, **kwargs: object) -> DLfDDataModule:
    args: dict[str, object] = {
        "root": str(root),
        "views": ["p1_left", "p2_left"],
        "window": 3,
        "image_size": (24, 32),
        "batch_size": 4,
        "cache_dir": str(tmp_path / "cache"),
        "cache_workers": 0,
        "test_fraction": 0.2,
        "val_fraction": 0.3,
    }
    args.update(kwargs)
    return make_datamodule(**args)


def test_split_is_by_trial_seeded_and_disjoint() -> None:
    train, val, test = split_trials(list(range(1, 51)), 0.2, 0.3, seed=0)
    assert (len(train), len(val), len(test)) == (28, 12, 10)
    assert sorted(train + val + test) == list(range(1, 51))
    assert split_trials(list(range(1, 51)), 0.2, 0.3, seed=0) == (train, val, test)
    assert split_trials(list(range(1, 51)), 0.2, 0.3, seed=1) != (train, val, test)


def test_items_batches_and_trial_split(tiny_root: Path, tmp_path: Path) -> None:
    dm = _dm(tiny_root, tmp_path)
    dm.prepare_data()
    dm.setup("fit")
    trials = {name: {int(ds[i][K.TRIAL]) for i in range(len(ds))} for name, ds in dm.datasets.items()}
    assert trials["train"] == set(dm.splits["train"])
    assert not (trials["train"] & trials["val"]) and not (trials["train"] & trials["test"])
    batch = next(iter(dm.train_dataloader()))
    assert batch[K.IMAGES].shape == (4, 3, 2, 3, 24, 32)
    assert batch[K.STATE].shape == (4, 3, dm.spec.state_dim) and batch[K.CALIBRATION].shape == (4, 2, 24)


def test_stats_come_from_training_trials_only(tiny_root: Path, tmp_path: Path) -> None:
    dm = _dm(tiny_root, tmp_path, train_trials=[1, 2, 3], val_trials=[4], test_trials=[5, 6])
    dm.setup("fit")
    states = np.concatenate([s.state for s in dm.datasets["train"].sequences])
    np.testing.assert_allclose(dm.statistics()["state_mean"], states.mean(0))
    other = _dm(tiny_root, tmp_path, train_trials=[4, 5, 6], val_trials=[1], test_trials=[2, 3])
    other.setup("fit")
    assert not np.allclose(other.statistics()["state_mean"], dm.statistics()["state_mean"])
    # the test trials do not move the statistics
    same_train = _dm(tiny_root, tmp_path, train_trials=[1, 2, 3], val_trials=[5], test_trials=[4])
    same_train.setup("fit")
    np.testing.assert_array_equal(same_train.statistics()["pose_mean"], dm.statistics()["pose_mean"])


def test_frames_come_from_the_cache_as_memory_maps(tiny_root: Path, tmp_path: Path) -> None:
    dm = _dm(tiny_root, tmp_path)
    dm.prepare_data()
    dm.setup("fit")
    frames = dm.datasets["train"].sequences[0].frames[0]
    assert isinstance(frames, np.memmap)
    assert len(list((tmp_path / "cache").rglob("*.npy"))) == 6 * 2


def test_bad_configuration_is_refused_with_the_reason(tiny_root: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="views must be distinct names"):
        _dm(tiny_root, tmp_path, views=["p1_left", "p1_left"])
    with pytest.raises(DatasetError, match="give all three"):
        _dm(tiny_root, tmp_path, train_trials=[1])
    with pytest.raises(DatasetError, match=r"trials \[2\] appear in more than one"):
        _dm(tiny_root, tmp_path, train_trials=[1, 2], val_trials=[2], test_trials=[3]).setup("fit")
    with pytest.raises(DatasetError, match=r"trials \[9\] are not in"):
        _dm(tiny_root, tmp_path, train_trials=[1, 2], val_trials=[9], test_trials=[3]).setup("fit")
    with pytest.raises(DatasetError, match=r"views \['p3_left'\] have no video"):
        _dm(tiny_root, tmp_path, views=["p1_left", "p3_left"]).setup("fit")
    with pytest.raises(DatasetError, match="does not exist"):
        _dm(tmp_path / "missing", tmp_path).setup("fit")
    with pytest.raises(DatasetError, match="the val split is empty"):
        _dm(tiny_root, tmp_path, trials=[1, 2], test_fraction=0.5, val_fraction=0.0).setup("fit")


def test_synthetic_data_is_written_on_first_use_to_the_default_root_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # the default root is relative to the working folder, as the quickstart runs
    root = Path(DEFAULT_SYNTHETIC_ROOT)
    dm = _dm(root, tmp_path, synthetic_trials=5, synthetic_samples=(12, 15), window=1)
    dm.prepare_data()
    dm.setup("fit")
    assert (root / "Data" / "5" / "Data.mat").is_file()
    assert len(dm.datasets["test"]) > 0
    # a mistyped root is an error that names it and says how to make data there, not a new dataset
    typo = tmp_path / "data" / "synthtic"
    with pytest.raises(DatasetError, match=rf"'{typo}' does not exist.*synth --out {typo} --trials 5"):
        _dm(typo, tmp_path, synthetic_trials=5).prepare_data()
    assert not typo.exists()


def test_velocity_state_is_the_pose_change_constant_velocity_extrapolates(tiny_root: Path, tmp_path: Path) -> None:
    dm = _dm(tiny_root, tmp_path, include_velocity=True, include_arm1=True)
    assert dm.spec.state_dim == 33  # Arm 2 pose + joints, Arm 2 pose change, Arm 1 pose + joints
    dm.prepare_data()
    dm.setup("fit")
    for index in (0, 10):  # the first sample of a trial (no previous one: zero) and a later one
        item = dm.datasets["train"][index]
        assert item[K.STATE].shape == (3, 33)
        change = (item[K.CURRENT_POSE] - item[K.PREVIOUS_POSE]).double()  # (7,)
        np.testing.assert_allclose(item[K.STATE][-1, 13:20].double(), change, atol=1e-6)
    assert float(dm.datasets["train"][10][K.STATE][-1, 17:20].abs().max()) > 0  # Arm 2 moves (position: last 3)


def test_an_existing_root_with_other_trials_is_used_with_a_warning(
    tiny_root: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    dm = _dm(tiny_root, tmp_path, synthetic_trials=40)
    with caplog.at_level("WARNING"):
        dm.prepare_data()
        dm.setup("fit")
        dm.setup("test")
    assert caplog.text.count(f"{tiny_root} already holds 6 trials; synthetic.trials=40") == 1  # once a fit
    assert len(available_trials(tiny_root)) == 6  # nothing written over it


def test_a_synthetic_root_of_another_generator_is_used_with_a_warning(
    tiny_copy: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Data written by an older generator follows other motion than its seed now gives: say so, and delete."""
    assert generator_version(tiny_copy) == GENERATOR_VERSION  # the writer records its version
    with caplog.at_level("WARNING"):
        _dm(tiny_copy, tmp_path, synthetic_trials=6).prepare_data()
    assert "generator" not in caplog.text  # the current generator's data: no warning
    (tiny_copy / GENERATOR_FILE).unlink()  # as 0.8 wrote it
    with caplog.at_level("WARNING"):
        _dm(tiny_copy, tmp_path, synthetic_trials=6).prepare_data()
    assert f"{tiny_copy} has no {GENERATOR_FILE}: if it is synthetic data written by 0.8 or earlier" in caplog.text
    (tiny_copy / GENERATOR_FILE).write_text("1\n")
    caplog.clear()
    with caplog.at_level("WARNING"):
        _dm(tiny_copy, tmp_path, synthetic_trials=6).prepare_data()
    assert f"{tiny_copy} was written by synthetic generator 1, this package's is {GENERATOR_VERSION}" in caplog.text
    assert len(available_trials(tiny_copy)) == 6  # nothing written over it
    (tiny_copy / GENERATOR_FILE).write_text("two\n")
    with pytest.raises(DatasetError, match=rf"{GENERATOR_FILE}: expected the generator version, an integer"):
        generator_version(tiny_copy)


def test_the_state_options_reach_the_served_state(tiny_root: Path, tmp_path: Path) -> None:
    dm = _dm(tiny_root, tmp_path, command_history=2, include_progress=True, include_pose=False)
    names = [name for name, _ in dm.spec.state_fields]
    assert names == ["arm2_command_offsets", "arm2_displacement", "arm1_displacement", "elapsed_samples"]
    dm.prepare_data()
    dm.setup("fit")
    train = dm.datasets["train"]
    sequence = train.sequences[0]
    item = train[5]  # sample 5 of the first training trial
    assert int(item[K.TIME]) == 5 and item[K.STATE].shape == (3, dm.spec.state_dim)
    last = item[K.STATE][-1].double()  # the state of step t
    # the first offset is the command sent at t-1 relative to the pose at t, what the batch serves as last command
    np.testing.assert_allclose(last[:7], (item[K.LAST_COMMAND] - item[K.CURRENT_POSE]).double(), atol=1e-5)
    np.testing.assert_allclose(last[14:21], sequence.current_pose[5] - sequence.current_pose[0], atol=1e-5)
    assert float(last[-1]) == 5.0  # samples elapsed


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"horizon": 0}, r"window, sample_stride and horizon must be >= 1 \(got 3, 1, 0\)"),
        ({"command_history": -1}, r"the state fields: command_history must be >= 0 commands, got -1"),
        ({"include_pose": False}, r"the state fields: the robot state is empty"),
    ],
)
def test_bad_horizon_and_state_options_are_named(tiny_root: Path, tmp_path: Path, kwargs: dict, message: str) -> None:
    with pytest.raises(DatasetError, match=message):
        _dm(tiny_root, tmp_path, **kwargs)


def test_a_training_resample_changes_the_training_loader_only(tiny_root: Path, tmp_path: Path) -> None:
    dm = make_datamodule(root=str(tiny_root), cache_dir=str(tmp_path), cache_workers=0, image_size=(24, 32))
    with pytest.raises(RuntimeError, match="setup"):
        dm.train_window_trials()
    dm.prepare_data()
    dm.setup("fit")
    trials = dm.train_window_trials()
    assert set(trials.tolist()) == set(dm.splits["train"]) and len(trials) == len(dm.datasets["train"])
    statistics = dm.statistics()["state_std"].copy()
    first = trials[0]
    twice = np.concatenate([np.flatnonzero(trials == first)] * 2)  # one trial, drawn twice
    dm.resample_training(twice)
    served = [int(t) for batch in dm.train_dataloader() for t in batch[K.TRIAL]]
    assert sorted(served) == [int(first)] * len(twice)
    assert len(dm.val_dataloader().dataset) == len(dm.datasets["val"])  # validation is not resampled
    np.testing.assert_array_equal(dm.statistics()["state_std"], statistics)  # nor the statistics
    dm.setup("fit")  # Lightning sets up again at every fit: the resample stays
    assert len([t for batch in dm.train_dataloader() for t in batch[K.TRIAL]]) == len(twice)
    dm.resample_training(None)
    assert len([t for batch in dm.train_dataloader() for t in batch[K.TRIAL]]) == len(trials)
    with pytest.raises(ValueError, match=rf"indices must lie in \[0, {len(trials)}\), got 0\.\.{len(trials)}"):
        dm.resample_training(np.array([0, len(trials)]))
