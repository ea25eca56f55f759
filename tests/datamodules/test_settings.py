"""The DataModule's grouped settings: YAML, command line, --print_config, old flat configs and checkpoints."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from helpers import QUICKSTART, REPO

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
from dlfd_lightning.datamodules.settings import (
    FLAT_KEYS,
    GROUPS,
    Source,
    Split,
    Windows,
    flatten_settings,
    group_settings,
)
from dlfd_lightning.io.format import CHECKPOINT_FORMAT, FORMAT_KEY
from dlfd_lightning.training.cli import build_cli

FLAT = {"root": "data/x", "views": ["p1_left"], "window": 2, "split_seed": 3, "synthetic_trials": 4, "batch_size": 8}
GROUPED = {
    "source": {"root": "data/x", "views": ["p1_left"]},
    "windows": {"window": 2},
    "split": {"seed": 3},
    "synthetic": {"trials": 4},
    "loader": {"batch_size": 8},
}


def _data(args: list[str]) -> DLfDDataModule:
    cli = build_cli(args, run=False)
    assert isinstance(cli.datamodule, DLfDDataModule)
    return cli.datamodule


def test_every_flat_name_has_one_group_and_field() -> None:
    assert len(FLAT_KEYS) == 30 and len(set(FLAT_KEYS.values())) == 30
    fields = {(group, f.name) for group, cls in GROUPS.items() for f in dataclasses.fields(cls)}
    # the settings that came after the flat form have no flat name
    assert set(FLAT_KEYS.values()) == fields - {("source", "format"), ("split", "predict")} - {
        ("lerobot", f.name) for f in dataclasses.fields(GROUPS["lerobot"])
    }
    assert FLAT_KEYS["split_seed"] == ("split", "seed") and FLAT_KEYS["synthetic_samples"] == ("synthetic", "samples")
    assert flatten_settings(group_settings(FLAT, strict=False)) == FLAT


def test_the_grouped_form_parses_from_yaml_and_the_command_line(tmp_path: Path) -> None:
    config = yaml.safe_load(Path(QUICKSTART).read_text())
    config["data"]["split"] = {"trials": [1, 2, 3, 4, 5, 6]}
    path = tmp_path / "fit.yaml"
    path.write_text(yaml.safe_dump(config))
    split = ["--data.split.val_trials", "[4]", "--data.split.train_trials=[1, 2]", "--data.split.test_trials", "[3]"]
    dm = _data(["--config", str(path), *split, "--data.windows.window", "3"])
    assert dm.split == Split(trials=(1, 2, 3, 4, 5, 6), train_trials=(1, 2), val_trials=(4,), test_trials=(3,))
    assert dm.windows == Windows(window=3, sample_stride=1) and dm.synthetic.trials == 80
    assert dm.state.command_history == 3 and dm.state.include_velocity  # the quickstart's, not the defaults
    assert isinstance(dm.source, Source) and dm.source.views == ("p1_left", "p2_left")
    # the hyperparameters are plain data, one mapping per group: a checkpoint holds them under weights_only
    assert set(dm.hparams) == set(GROUPS) and dm.hparams["split"]["val_trials"] == [4]
    torch.save(dict(dm.hparams), tmp_path / "hp.pt")
    assert torch.load(tmp_path / "hp.pt", weights_only=True) == dict(dm.hparams)


@pytest.mark.slow
def test_print_config_and_help_show_the_groups() -> None:
    env_run = [sys.executable, "-m", "dlfd_lightning", "fit", "--config", QUICKSTART]
    printed = subprocess.run([*env_run, "--print_config"], capture_output=True, text=True, cwd=REPO, check=True)
    data = yaml.safe_load(printed.stdout)["data"]
    assert list(data) == list(GROUPS)
    assert data["source"]["views"] == ["p1_left", "p2_left"] and data["synthetic"]["samples"] == [60, 90]
    helped = subprocess.run([*env_run, "--help"], capture_output=True, text=True, cwd=REPO, check=True).stdout
    assert "--data.split.val_trials" in helped and "Explicit validation trials." in " ".join(helped.split())


def test_every_config_in_the_repository_is_grouped() -> None:
    paths = [*(REPO / "configs").rglob("*.yaml"), *(REPO / "zoo").glob("*/config.yaml")]
    assert len(paths) > 30
    for path in paths:
        content = yaml.safe_load(path.read_text())
        sections = [content["data"], *(row.get("data", {}) for row in content.get("rows", []))]
        for section in sections:
            assert set(section) <= set(GROUPS), (path, sorted(section))


def test_an_old_flat_config_or_flag_is_an_error_naming_the_grouped_key(tmp_path: Path) -> None:
    old = yaml.safe_load(Path(QUICKSTART).read_text())
    old["data"] = flatten_settings(old["data"])  # the section as earlier releases wrote it
    assert "synthetic_trials" in old["data"] and "root" in old["data"]
    path = tmp_path / "old.yaml"
    path.write_text(yaml.safe_dump(old))
    with pytest.raises(
        Exception, match=r"the config: data: .*removed in 1\.0: write .*synthetic_trials as synthetic\.trials"
    ):
        _data(["--config", str(path)])
    with pytest.raises(DatasetError, match=r"write --data\.window as --data\.windows\.window, --data\.split_seed as"):
        _data(["--config", QUICKSTART, "--data.window", "3", "--data.split_seed=5"])


def test_from_config_reads_the_grouped_form_and_names_what_it_does_not_know() -> None:
    grouped = DLfDDataModule.from_config(GROUPED)
    with pytest.raises(DatasetError, match=r"removed in 1\.0: write .*split_seed as split\.seed"):
        DLfDDataModule.from_config(FLAT)
    flat = DLfDDataModule.from_config(group_settings(FLAT, strict=False))  # an earlier release's checkpoint
    assert dict(flat.hparams) == dict(grouped.hparams)
    with pytest.raises(DatasetError, match=r"unknown key\(s\) \['colour'\]"):
        DLfDDataModule.from_config({"colour": 1})
    with pytest.raises(DatasetError, match=r"windows: .*'stride'.*its settings are \['window', 'sample_stride'"):
        DLfDDataModule.from_config({"windows": {"stride": 2}})
    with pytest.raises(DatasetError, match=r"window and windows\.window are one setting"):
        group_settings({"window": 2, "windows": {"window": 3}}, strict=False)


@pytest.mark.parametrize("form", ["flat", "grouped"])
def test_a_checkpoints_datamodule_hyperparameters_load_flat_or_grouped(tmp_path: Path, form: str) -> None:
    hparams = {**FLAT, "_instantiator": "lightning.pytorch.cli.instantiate_module"} if form == "flat" else GROUPED
    path = tmp_path / "fit.ckpt"
    checkpoint = {"state_dict": {}, "hyper_parameters": {}, FORMAT_KEY: CHECKPOINT_FORMAT}
    torch.save({**checkpoint, "datamodule_hyper_parameters": hparams}, path)
    dm = DLfDDataModule.load_from_checkpoint(path)  # an earlier release's flat ones load as they are
    assert dm.source.root == "data/x" and dm.windows.window == 2 and dm.split.seed == 3 and dm.loader.batch_size == 8
    assert dict(dm.hparams) == dict(DLfDDataModule.from_config(GROUPED).hparams)
