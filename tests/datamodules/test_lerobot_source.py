"""Everything downstream of the reader on a LeRobotDataset: the data module's windows and statistics, a fit and test
through the real CLI, the policy's calibration, the frame cache's entries."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import ONE_SHORT_EPOCH, QUICKSTART, cli_args, make_datamodule, only
from lerobot_helpers import POSITION_MAPPING, position_dataset

from dlfd_lightning.apps.deploy.policy import Policy
from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.datamodules.settings import Loader, Source
from dlfd_lightning.main import main

SPLIT = {"train_trials": [1, 2, 3, 4], "val_trials": [5], "test_trials": [6]}


def _module(root: Path, cache: Path, **settings: object) -> DLfDDataModule:
    dm = make_datamodule(
        root=str(root), cache_dir=str(cache), cache_workers=0, image_size=(24, 32), window=3, horizon=2,
        command_history=2, include_velocity=True, **SPLIT, **settings,
    )  # fmt: skip
    dm.prepare_data()
    dm.setup("fit")
    return dm


def test_the_data_module_serves_a_lerobot_export_as_it_serves_the_dlfd_folder(
    tiny_root: Path, tiny_lerobot: Path, tmp_path: Path
) -> None:
    dlfd, lerobot = _module(tiny_root, tmp_path / "a"), _module(tiny_lerobot, tmp_path / "b")
    assert dlfd.spec == lerobot.spec and dlfd.splits == lerobot.splits
    for name, value in dlfd.statistics().items():
        np.testing.assert_array_equal(lerobot.statistics()[name], value, err_msg=name)
    for split in ("train", "val"):
        a, b = dlfd.datasets[split], lerobot.datasets[split]
        assert len(a) == len(b)
        for index in range(0, len(a), 7):
            x, y = a[index], b[index]
            for key in x:
                if key == K.IMAGES:
                    assert np.abs(x[key].numpy().astype(int) - y[key].numpy()).mean() < 2.5
                else:
                    np.testing.assert_array_equal(x[key].numpy(), y[key].numpy(), err_msg=key)


def test_the_format_is_detected_or_named(tiny_root: Path, tiny_lerobot: Path, tmp_path: Path) -> None:
    def module(root: Path, format: str) -> DLfDDataModule:
        return DLfDDataModule(source=Source(root=str(root), format=format), loader=Loader(cache_dir=str(tmp_path)))

    with pytest.raises(DatasetError, match=r"meta/info\.json is missing: .* is not a LeRobotDataset"):
        module(tiny_root, "lerobot").setup("fit")
    with pytest.raises(DatasetError, match=r"has no Data/ folder; it is not in the d-lfd layout"):
        module(tiny_lerobot, "dlfd").setup("fit")
    with pytest.raises(DatasetError, match=r"source\.format must be one of \['auto', 'dlfd', 'lerobot'\]"):
        module(tiny_lerobot, "hdf5")


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_a_fit_and_test_on_a_lerobot_folder_through_the_cli_score_the_baselines_as_on_dlfd(
    tiny_root: Path, tiny_lerobot: Path, tmp_path: Path
) -> None:
    split = [f"--data.split.{k}={v}" for k, v in SPLIT.items()]
    runs = {}
    for name, root in (("dlfd", tiny_root), ("lerobot", tiny_lerobot)):
        main(cli_args("fit", QUICKSTART, root, tmp_path, name, *ONE_SHORT_EPOCH, *split))
        runs[name] = json.loads(only(tmp_path / name, "test_metrics.json").read_text())
    assert runs["lerobot"].keys() == runs["dlfd"].keys()
    baselines = [k for k in runs["dlfd"] if "persistence" in k or "last_command" in k or "constant_velocity" in k]
    assert baselines  # the baselines read the kinematics only, which the export keeps bit for bit
    assert {k: runs["lerobot"][k] for k in baselines} == {k: runs["dlfd"][k] for k in baselines}
    ckpt = only(tmp_path / "lerobot", "best.ckpt")
    policy, reference = Policy.from_checkpoint(ckpt, root=tiny_lerobot), Policy.from_checkpoint(ckpt, root=tiny_root)
    np.testing.assert_array_equal(policy.calibration, reference.calibration)


def test_the_frame_cache_names_a_lerobot_entry_by_its_camera_and_first_frame(
    tiny_lerobot: Path, tmp_path: Path
) -> None:
    _module(tiny_lerobot, tmp_path)
    names = sorted(p.name.split("-")[0] for p in tmp_path.glob("*.npy"))
    assert len(names) == 12 and names[0].startswith("observation.images.p1_left_chunk_000_file_000_from0")
    sidecar = json.loads(next(tmp_path.glob("*.json")).read_text())
    # keyed by its decoder, and the sidecar names the library that decoded it
    assert sidecar["parts"]["decoder"] == "pyav" and "pyav" in sidecar and "opencv" not in sidecar


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_a_fit_runs_on_the_dataset_lerobot_wrote(lerobot_fixture: Path, tmp_path: Path) -> None:
    split = ["--data.split.train_trials=[1]", "--data.split.val_trials=[2]", "--data.split.test_trials=[3]"]
    main(cli_args("fit", QUICKSTART, lerobot_fixture, tmp_path, "fit", *ONE_SHORT_EPOCH, *split))
    metrics = json.loads(only(tmp_path / "fit", "test_metrics.json").read_text())
    # LeRobot's float32 kinematics: last_command's error on trial 3 is the d-lfd reader's to float32 rounding
    assert metrics["last_command"]["pos_mm"] == pytest.approx(0.008368, rel=1e-3)
    assert np.isfinite(metrics["model"]["pos_mm"])


def test_a_fit_reads_another_robots_position_actions_through_the_mapping(tmp_path: Path) -> None:
    root = position_dataset(tmp_path / "other", episodes=4, length=30)
    mapping = [
        f"--data.lerobot.{k}={json.dumps(list(v))}"
        for k, v in (("measured", POSITION_MAPPING.measured), ("joints", ()), ("other_pose", ()), ("other_joints", ()))
    ]
    split = ["--data.split.train_trials=[1, 2]", "--data.split.val_trials=[3]", "--data.split.test_trials=[4]"]
    main(cli_args("fit", QUICKSTART, root, tmp_path, "fit", *ONE_SHORT_EPOCH, *split, *mapping,
                  "--data.lerobot.action_layout", "position", "--data.source.views", "[top]"))  # fmt: skip
    metrics = json.loads(only(tmp_path / "fit", "test_metrics.json").read_text())
    # the action is the position 0.1 ahead on every axis: persistence errs by sqrt(3) * 0.1, the orientation by 0
    assert metrics["persistence"]["pos_mm"] == pytest.approx(0.1 * 3**0.5, rel=1e-5)
    assert metrics["persistence"]["rot_deg"] == metrics["model"]["rot_deg"] == 0.0
    assert np.isfinite(metrics["model"]["pos_mm"])
