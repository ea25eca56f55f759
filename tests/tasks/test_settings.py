"""The tasks' grouped settings: YAML, command line, --print_config, old flat configs, checkpoints and the zoo."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import lightning
import pytest
import torch
import yaml
from helpers import QUICKSTART, REPO, save_task_checkpoint

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.spec import DataSpec
from dlfd_lightning.io.pretrained import load_pretrained
from dlfd_lightning.tasks.ensemble import EnsembleTask
from dlfd_lightning.tasks.kf_rmlp import KFRMLPTask
from dlfd_lightning.tasks.regression import CNNRegressionTask
from dlfd_lightning.tasks.sequence import RecurrentTask
from dlfd_lightning.tasks.settings import (
    FLAT_KEYS,
    GROUPS,
    KF_FILTER,
    AugmentSettings,
    EncoderSettings,
    FusionSettings,
    flat_hparams,
    group_hparams,
)
from dlfd_lightning.training.cli import build_cli

TASKS = (CNNRegressionTask, RecurrentTask, KFRMLPTask)
FLAT_CNN: dict[str, Any] = {
    "backbone": "fcnn",
    "backbone_kwargs": {"widths": [4, 8]},
    "shared_encoder": False,
    "image_features": 6,
    "state_features": 5,
    "calibration_features": 0,
    "augment_shift": 1,
    "augment_jitter": 0.1,
    "head_hidden": [4],
}
GROUPED_CNN: dict[str, Any] = {
    "encoder": {"backbone": "fcnn", "kwargs": {"widths": [4, 8]}, "shared": False},
    "fusion": {"image_features": 6, "state_features": 5, "calibration_features": 0},
    "augment": {"shift": 1, "jitter": 0.1},
    "head_hidden": [4],
}
SPEC = DataSpec(window=2)


def _model_section(config: dict[str, Any]) -> dict[str, Any]:
    return dict(config["model"]["init_args"])


def test_every_flat_name_has_one_group_and_field_and_each_task_declares_its_groups() -> None:
    fields = {(group, f.name) for group, cls in GROUPS.items() for f in dataclasses.fields(cls)}
    assert set(FLAT_KEYS.values()) == fields and len(FLAT_KEYS) == len(fields)
    assert FLAT_KEYS["backbone_kwargs"] == ("encoder", "kwargs") and FLAT_KEYS["augment_shift"] == ("augment", "shift")
    for task in TASKS:
        assert set(task.SETTINGS) <= set(GROUPS) and all(GROUPS[name] is cls for name, cls in task.SETTINGS.items())
    assert flat_hparams(group_hparams(FLAT_CNN, CNNRegressionTask.SETTINGS, strict=False)) == FLAT_CNN
    with pytest.raises(ValueError, match=r"backbone and encoder\.backbone are one setting"):
        group_hparams({"backbone": "lenet", "encoder": {"backbone": "fcnn"}}, GROUPS, strict=False)
    with pytest.raises(ValueError, match=r"removed in 1\.0: write backbone as encoder\.backbone"):
        group_hparams({"backbone": "lenet"}, GROUPS)


def test_a_task_takes_its_groups_as_dataclasses_or_dicts_and_saves_plain_data(tmp_path: Path) -> None:
    torch.manual_seed(0)
    by_class = CNNRegressionTask(
        encoder=EncoderSettings(kwargs={"widths": [4, 8]}, shared=False),
        fusion=FusionSettings(6, 5, 0),
        augment=AugmentSettings(shift=1, jitter=0.1),
        head_hidden=[4],
        spec=SPEC,
    )
    torch.manual_seed(0)
    by_dict = CNNRegressionTask(spec=SPEC, **GROUPED_CNN)
    assert dict(by_class.hparams) == dict(by_dict.hparams)
    assert by_dict.hparams["augment"] == {"shift": 1, "jitter": 0.1, "command_offset": 0.0}
    for name, value in by_class.state_dict().items():
        assert torch.equal(value, by_dict.state_dict()[name]), name
    path = save_task_checkpoint(by_class, tmp_path / "grouped.ckpt")
    assert torch.load(path, weights_only=True)["hyper_parameters"]["encoder"]["shared"] is False
    # a mapping's missing fields keep the task's own defaults: KF-RMLP's filter is KF_FILTER, not EKFSettings'
    kf = KFRMLPTask(filter={"p0": 0.5}, spec=DataSpec(feature_dim=8, encoder_hash="x"))
    assert kf.filter_settings() == dataclasses.replace(KF_FILTER, p0=0.5)
    with pytest.raises(ValueError, match=r"encoder: .*'colour'.*its settings are \['backbone', 'kwargs'"):
        CNNRegressionTask(encoder={"colour": 1}, spec=SPEC)  # type: ignore[arg-type]


def test_the_grouped_form_parses_from_yaml_and_the_command_line() -> None:
    args = ["--config", QUICKSTART, "--model.init_args.augment.shift", "2", "--model.init_args.fusion.image_features=8"]
    model = build_cli(args, run=False).model
    assert isinstance(model, CNNRegressionTask)
    assert model.hparams["augment"]["shift"] == 2 and model.hparams["fusion"]["image_features"] == 8
    assert model.augment is not None and model.fusion.image is not None
    assert model.hparams["encoder"]["kwargs"] == {"widths": [16, 32, 64], "spatial_softmax": True}


@pytest.mark.slow
def test_print_config_shows_the_groups() -> None:
    run = [sys.executable, "-m", "dlfd_lightning", "fit", "--config", QUICKSTART, "--print_config"]
    printed = subprocess.run(run, capture_output=True, text=True, cwd=REPO, check=True)
    init_args = yaml.safe_load(printed.stdout)["model"]["init_args"]
    assert init_args["encoder"] == {
        "backbone": "fcnn",
        "kwargs": {"widths": [16, 32, 64], "spatial_softmax": True},
        "weights": None,
        "shared": True,
    }
    assert init_args["augment"] == {"shift": 0, "jitter": 0.0, "command_offset": 0.0}
    assert not set(init_args) & set(FLAT_KEYS)


def test_every_config_in_the_repository_is_grouped() -> None:
    paths = [*(REPO / "configs").rglob("*.yaml"), *(REPO / "zoo").glob("*/config.yaml")]
    assert len(paths) > 30

    def models(node: Any) -> list[dict[str, Any]]:
        if isinstance(node, dict):
            found = [node] if str(node.get("class_path", "")).startswith("dlfd_lightning.tasks.") else []
            return found + [m for v in node.values() for m in models(v)]
        return [m for v in node for m in models(v)] if isinstance(node, list) else []

    for path in paths:
        for model in models(yaml.safe_load(path.read_text())):
            assert not set(model.get("init_args") or {}) & set(FLAT_KEYS), (path, model)


def test_an_old_flat_config_or_flag_is_an_error_naming_the_grouped_key(tmp_path: Path) -> None:
    old = yaml.safe_load(Path(QUICKSTART).read_text())
    old["model"]["init_args"] = flat_hparams(_model_section(old))  # the section as earlier releases wrote it
    assert "backbone_kwargs" in old["model"]["init_args"]
    path = tmp_path / "old.yaml"
    path.write_text(yaml.safe_dump(old))
    with pytest.raises(Exception, match=r"removed in 1\.0: write .*backbone_kwargs as encoder\.kwargs"):
        build_cli(["--config", str(path)], run=False)
    flag = "--model.init_args.augment_shift"
    with pytest.raises(DatasetError, match=rf"removed in 1\.0: write {flag} as --model\.init_args\.augment\.shift"):
        build_cli(["--config", QUICKSTART, flag, "2"], run=False)


@pytest.mark.parametrize("form", ["flat", "grouped"])
def test_a_checkpoint_loads_flat_or_grouped(tmp_path: Path, form: str) -> None:
    task = CNNRegressionTask(spec=SPEC, **GROUPED_CNN)
    path = save_task_checkpoint(task, tmp_path / "task.ckpt")
    checkpoint = {**torch.load(path, weights_only=True), "pytorch-lightning_version": lightning.__version__}
    if form == "flat":  # as earlier releases saved it
        checkpoint["hyper_parameters"] = flat_hparams(checkpoint["hyper_parameters"])
        assert "shared_encoder" in checkpoint["hyper_parameters"]
    torch.save(checkpoint, path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        loaded = CNNRegressionTask.load_from_checkpoint(path)  # an earlier release's checkpoint loads as it is
    assert dict(loaded.hparams) == dict(task.hparams)
    for name, value in task.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[name]), name
    # an argument passed on loading replaces the saved one; a flat one is the user's, and refused
    with pytest.raises(ValueError, match=r"write augment_shift as augment\.shift"):
        CNNRegressionTask.load_from_checkpoint(path, augment_shift=3, strict=False)
    other = CNNRegressionTask.load_from_checkpoint(path, augment={"shift": 3}, strict=False)
    assert other.hparams["augment"] == {"shift": 3, "jitter": 0.1, "command_offset": 0.0}
    assert other.hparams["encoder"]["shared"] is False
    moved = CNNRegressionTask.load_from_checkpoint(path, augment={"jitter": 0.2}, strict=False)
    assert moved.hparams["augment"] == {"shift": 1, "jitter": 0.2, "command_offset": 0.0}


def test_an_ensemble_refuses_flat_member_init_args_and_reads_an_old_checkpoints() -> None:
    flat = {"class_path": "dlfd_lightning.tasks.regression.CNNRegressionTask", "init_args": FLAT_CNN}
    with pytest.raises(
        ValueError, match=r"member's init_args: the flat settings .* image_features as fusion\.image_features"
    ):
        EnsembleTask(member=flat, members=2, spec=SPEC)
    hparams = EnsembleTask.group_hparams({"member": flat, "members": 2}, strict=False)
    assert hparams["member"]["init_args"] == GROUPED_CNN


@pytest.mark.parametrize("name", ["fcnn_synthetic_p1p2", "gru_ensemble_dlfd_p1", "kf_rmlp_dlfd_p1"])
def test_a_zoo_entry_loads_unchanged_without_a_warning(name: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        task = load_pretrained(name)
    hparams = dict(task.hparams["member"]["init_args"] if isinstance(task, EnsembleTask) else task.hparams)
    assert "fusion" in hparams and not set(hparams) & set(FLAT_KEYS)
