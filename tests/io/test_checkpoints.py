"""Tests of the checkpoints module: plain-data checkpoints, one clear message for a bad file at every entry
point that reads one, format checks and the format-1 converter."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
from helpers import QUICKSTART, REPO, cli_args, make_datamodule, save_task_checkpoint

from dlfd_lightning import CNNRegressionTask, DataSpec, KFRMLPTask
from dlfd_lightning.core import constants as K
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.io.checkpoints import read_checkpoint
from dlfd_lightning.io.convert import convert_checkpoint
from dlfd_lightning.io.encoders import encoder_hash, load_encoder
from dlfd_lightning.io.format import CHECKPOINT_FORMAT, FORMAT_KEY
from dlfd_lightning.main import main

KF_RMLP = str(REPO / "configs" / "synthetic" / "kf_rmlp.yaml")
UNREADABLE = "cannot be read as a checkpoint with weights_only=True"


@pytest.fixture(scope="module")
def fitted(quickstart_ckpt: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The session's one-short-epoch quickstart fit on tiny data: (its last.ckpt, read-only; this module's work
    folder)."""
    return quickstart_ckpt, tmp_path_factory.mktemp("checkpoints")


@pytest.fixture
def corrupted(fitted: tuple[Path, Path], tmp_path: Path) -> Path:
    """The fitted checkpoint cut in half, as an interrupted copy leaves it."""
    data = fitted[0].read_bytes()
    path = tmp_path / "corrupted.ckpt"
    path.write_bytes(data[: len(data) // 2])
    return path


def test_a_task_checkpoint_loads_with_weights_only(fitted: tuple[Path, Path]) -> None:
    ckpt, _ = fitted
    saved = torch.load(ckpt, map_location="cpu", weights_only=True)  # raises if any object needs unpickling
    assert saved[FORMAT_KEY] == CHECKPOINT_FORMAT
    spec = DataSpec.from_dict(saved["hyper_parameters"]["spec"])
    assert spec.views == ("p1_left", "p2_left") and spec.image_size == (24, 32) and spec.state_dim == 13
    task = CNNRegressionTask.load_from_checkpoint(ckpt, map_location="cpu")
    assert task.spec == spec and bool(task.normalizer.fitted)
    for key, value in saved["state_dict"].items():
        torch.testing.assert_close(task.state_dict()[key], value, rtol=0, atol=0)


def test_spec_is_stored_as_plain_data_whatever_the_caller_passes() -> None:
    spec = DataSpec(views=("p2_left",), window=3, image_size=(32, 40))
    task = CNNRegressionTask(encoder={"backbone": "fcnn", "kwargs": {"widths": [4]}}, spec=spec)
    assert task.hparams["spec"] == spec.to_dict() and isinstance(task.hparams["spec"]["views"], list)
    assert CNNRegressionTask(encoder={"backbone": "fcnn", "kwargs": {"widths": [4]}}, spec=spec.to_dict()).spec == spec


def _clean_exit(capsys: pytest.CaptureFixture[str], args: list[str]) -> str:
    """Run the CLI, expect the one-paragraph error exit, return what it printed."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def test_a_corrupted_checkpoint_gets_the_same_clear_message_at_every_entry_point(
    fitted: tuple[Path, Path], corrupted: Path, tiny_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, work = fitted
    # fit with --data.frames.encoder_ckpt: the data module reads it for the feature cache
    err = _clean_exit(
        capsys, cli_args("fit", KF_RMLP, tiny_root, work, "kf", "--data.frames.encoder_ckpt", str(corrupted))
    )
    assert f"encoder_ckpt {corrupted} {UNREADABLE}" in err
    # test --ckpt_path: read before Lightning's own weights_only load would fail with an UnpicklingError
    err = _clean_exit(capsys, cli_args("test", QUICKSTART, tiny_root, work, "test", "--ckpt_path", str(corrupted)))
    assert f"ckpt_path {corrupted} {UNREADABLE}" in err
    # the KF-RMLP set-up copies the encoder's fusion from its checkpoint
    kf = KFRMLPTask(spec=DataSpec(feature_dim=8, encoder_hash="x"))
    with pytest.raises(CheckpointError, match=f"encoder_ckpt {corrupted} {UNREADABLE}"):
        kf.load_fusion(corrupted)
    # and from Python
    with pytest.raises(CheckpointError, match=f"checkpoint {corrupted} {UNREADABLE}"):
        CNNRegressionTask.load_from_checkpoint(corrupted)


def test_missing_and_foreign_files_are_named(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=r"ckpt_path .*nowhere\.ckpt is not a file"):
        read_checkpoint(tmp_path / "nowhere.ckpt", "ckpt_path")
    torch.save({"state_dict": {}, "hyper_parameters": {}}, tmp_path / "foreign.ckpt")
    with pytest.raises(CheckpointError, match="not written by a dlfd_lightning task"):
        read_checkpoint(tmp_path / "foreign.ckpt")
    torch.save({"weights": torch.zeros(1)}, tmp_path / "bare.ckpt")
    with pytest.raises(CheckpointError, match="not a Lightning checkpoint"):
        read_checkpoint(tmp_path / "bare.ckpt")
    torch.save({"state_dict": {}, "hyper_parameters": {}, FORMAT_KEY: 99}, tmp_path / "future.ckpt")
    with pytest.raises(CheckpointError, match="format 99"):
        read_checkpoint(tmp_path / "future.ckpt")


DELTA_MEAN = torch.tensor([0.0, 0, 0, 0, 0.01, -0.02, 0.005], dtype=torch.float64)


def _as_delta_model(saved: dict[str, Any]) -> None:
    """Make ``saved`` a format-2 delta model (pose = current + delta_mean + output * delta_std) that predicts
    what the residual model predicts with a zero output bias shift: its bias is lowered by delta_mean / std."""
    state = saved["state_dict"]
    std = state.pop("normalizer.residual_std")[0]  # (7,)
    state["normalizer.delta_mean"], state["normalizer.delta_std"] = DELTA_MEAN.clone(), std
    bias = [k for k in state if k.startswith("head.") and k.endswith(".bias")][-1]
    varies = std > 1e-9
    state[bias] = state[bias] - torch.where(varies, DELTA_MEAN / torch.where(varies, std, 1.0), 0.0).float()
    saved["hyper_parameters"].pop("residual_to")
    saved[FORMAT_KEY] = 2


def _as_format_1(ckpt: Path, target: Path, **extra: object) -> Path:
    """What dlfd_lightning 0.1 wrote for the same model: the spec's fields as separate hyperparameters."""
    saved = torch.load(ckpt, map_location="cpu", weights_only=True)
    _as_delta_model(saved)
    spec = saved["hyper_parameters"].pop("spec")
    saved["hyper_parameters"].update(
        num_views=len(spec["views"]),
        in_chans=spec["in_chans"],
        state_dim=sum(size for _, size in spec["state_fields"]),
        calibration_dim=spec["calibration_dim"],
        window=spec["window"],
        views=spec["views"],
        image_size=spec["image_size"],
        **extra,
    )
    saved[FORMAT_KEY] = 1
    torch.save(saved, target)
    return target


def test_an_old_checkpoint_is_refused_with_the_converter_named_and_converts(
    fitted: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], tiny_root: Path
) -> None:
    ckpt, work = fitted
    old = _as_format_1(ckpt, tmp_path / "old.ckpt")
    with pytest.raises(CheckpointError, match=r"format 1 .*python -m dlfd_lightning convert OLD\.ckpt NEW\.ckpt"):
        CNNRegressionTask.load_from_checkpoint(old)
    err = _clean_exit(capsys, cli_args("test", QUICKSTART, tiny_root, work, "old", "--ckpt_path", str(old)))
    assert "format 1" in err

    main(["convert", str(old), str(tmp_path / "new.ckpt")])
    new = torch.load(tmp_path / "new.ckpt", map_location="cpu", weights_only=True)
    original = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert new["hyper_parameters"]["spec"] == original["hyper_parameters"]["spec"]
    assert new[FORMAT_KEY] == CHECKPOINT_FORMAT and old.exists()
    assert encoder_hash(load_encoder(tmp_path / "new.ckpt")[0].encoder, new["hyper_parameters"]) == (
        load_encoder(ckpt)[0].identity
    )
    with pytest.raises(CheckpointError, match="exists"):
        convert_checkpoint(old, tmp_path / "new.ckpt")
    with pytest.raises(CheckpointError, match="of format 3 already"):
        convert_checkpoint(tmp_path / "new.ckpt", tmp_path / "newer.ckpt")


def test_a_converted_delta_model_predicts_the_poses_the_old_formula_gave(
    fitted: tuple[Path, Path], tmp_path: Path, tiny_root: Path
) -> None:
    ckpt, _ = fitted
    saved = torch.load(ckpt, map_location="cpu", weights_only=True)
    saved["hyper_parameters"]["residual_to"] = "persistence"
    torch.save(saved, tmp_path / "persistence.ckpt")  # the same weights as a residual-to-persistence model
    _as_delta_model(saved)
    torch.save(saved, tmp_path / "old.ckpt")
    with pytest.raises(CheckpointError, match=r"format 2 .*python -m dlfd_lightning convert OLD\.ckpt NEW\.ckpt"):
        CNNRegressionTask.load_from_checkpoint(tmp_path / "old.ckpt")
    convert_checkpoint(tmp_path / "old.ckpt", tmp_path / "new.ckpt")
    converted = CNNRegressionTask.load_from_checkpoint(tmp_path / "new.ckpt").eval()
    assert converted.residual_to == "persistence"
    batch = _test_batch(tiny_root, tmp_path)
    with torch.no_grad():
        output = converted(batch)  # (B, 1, 7)
        old_formula = (
            batch[K.CURRENT_POSE]
            + DELTA_MEAN
            + (output[:, 0] - _shift(saved)) * saved["state_dict"]["normalizer.delta_std"]
        )
        old_formula[:, :4] = torch.nn.functional.normalize(old_formula[:, :4], dim=-1)
        torch.testing.assert_close(converted.predict_pose(batch, output)[:, 0], old_formula, rtol=0, atol=1e-6)
        # and it is the model the delta checkpoint was made from, shifted only by the folded mean
        unshifted = CNNRegressionTask.load_from_checkpoint(tmp_path / "persistence.ckpt").eval()
        torch.testing.assert_close(converted(batch), unshifted(batch), rtol=0, atol=1e-5)
    saved["state_dict"]["normalizer.delta_std"][5] = 0.0  # a constant delta on a dimension without spread
    torch.save(saved, tmp_path / "lossy.ckpt")
    with pytest.raises(CheckpointError, match="no output bias can carry it"):
        convert_checkpoint(tmp_path / "lossy.ckpt", tmp_path / "lossy-new.ckpt")


def _shift(saved: dict[str, Any]) -> torch.Tensor:
    std = saved["state_dict"]["normalizer.delta_std"]
    return torch.where(std > 1e-9, DELTA_MEAN / torch.where(std > 1e-9, std, 1.0), 0.0)


def _test_batch(tiny_root: Path, tmp_path: Path) -> dict[str, torch.Tensor]:
    dm = make_datamodule(
        root=str(tiny_root), image_size=(24, 32), sample_stride=4, cache_dir=str(tmp_path / "cache"), cache_workers=0
    )
    dm.prepare_data()
    dm.setup("test")
    windows = dm.datasets["test"]
    return windows.__getitems__(list(range(min(len(windows), 8))))


def test_convert_maps_old_state_sizes_to_named_fields(fitted: tuple[Path, Path], tmp_path: Path) -> None:
    ckpt, _ = fitted
    old = _as_format_1(ckpt, tmp_path / "old.ckpt")
    saved = torch.load(old, weights_only=True)
    saved["hyper_parameters"]["state_dim"] = 33
    torch.save(saved, old)
    convert_checkpoint(old, tmp_path / "new.ckpt")
    spec = DataSpec.from_dict(torch.load(tmp_path / "new.ckpt", weights_only=True)["hyper_parameters"]["spec"])
    assert [name for name, _ in spec.state_fields] == [
        "arm2_pose",
        "arm2_joints",
        "arm2_velocity",
        "arm1_pose",
        "arm1_joints",
    ]
    saved["hyper_parameters"]["state_dim"] = 14
    torch.save(saved, old)
    with pytest.raises(CheckpointError, match="state_dim 14"):
        convert_checkpoint(old, tmp_path / "other.ckpt")
    del saved["hyper_parameters"]["views"]
    torch.save(saved, old)
    with pytest.raises(CheckpointError, match=r"lacks the format-1 hyperparameters \['views'\]"):
        convert_checkpoint(old, tmp_path / "third.ckpt")


def test_a_checkpoint_for_other_data_is_refused_by_name(tmp_path: Path) -> None:
    task = CNNRegressionTask(encoder={"backbone": "fcnn", "kwargs": {"widths": [4]}}, spec=DataSpec(window=2))
    path = save_task_checkpoint(task, tmp_path / "w2.ckpt")
    other = CNNRegressionTask(encoder={"backbone": "fcnn", "kwargs": {"widths": [4]}}, spec=DataSpec(window=3))
    with pytest.raises(CheckpointError, match=r"window: model 2, data 3"):
        other.on_load_checkpoint(torch.load(path, weights_only=True))
