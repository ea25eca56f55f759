"""The model zoo: every shipped entry verifies, loads by name and reproduces its output; bad files are refused."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import lightning
import numpy as np
import pytest
import torch
from conftest import REAL_ROOT
from helpers import REPO
from policy_helpers import stream_trial

from dlfd_lightning.apps.deploy.policy import Policy
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.io import zoo, zoo_registry
from dlfd_lightning.io.pretrained import load_pretrained
from dlfd_lightning.io.zoo_cards import render_card
from dlfd_lightning.io.zoo_entry import ENTRY_FILE, read_entry_file
from dlfd_lightning.main import main
from dlfd_lightning.tasks.regression import CNNRegressionTask

ENTRIES = zoo.list_pretrained()
REAL_ENTRIES = [name for name in ENTRIES if "_dlfd_" in name]
TINY_SPEC = {"views": ["p1_left", "p2_left"], "window": 1, "image_size": [24, 32]}


@pytest.fixture
def tiny_entry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> zoo_registry.Weights:
    """An untrained tiny CNN written as an entry of a private zoo folder and registered under ``tiny``."""
    task = CNNRegressionTask(encoder={"backbone": "fcnn", "kwargs": {"widths": [4, 8]}}, spec=TINY_SPEC)
    folder = tmp_path / "zoo"
    _, digest = zoo.save_entry(task, folder / "tiny")
    weights = zoo_registry.Weights(
        name="tiny",
        sha256=digest,
        task_class="dlfd_lightning.tasks.regression.CNNRegressionTask",
        views=("p1_left", "p2_left"),
        window=1,
        image_size=(24, 32),
        horizon=1,
        data="none: untrained",
    )
    monkeypatch.setenv(zoo.ZOO_DIR_VARIABLE, str(folder))
    monkeypatch.setenv("DLFD_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setitem(zoo_registry.REGISTRY, "tiny", weights)
    return weights


@pytest.mark.parametrize("name", ENTRIES)
def test_every_entry_verifies_loads_by_name_and_gives_its_recorded_output(name: str) -> None:
    weights = zoo.get_weights(name)
    path = zoo.verify(name)
    assert path.read_bytes()[8:9] == b"{"  # a safetensors file: a length, then a JSON header; no pickle
    task = load_pretrained(f"zoo:{name}")
    assert not task.training and not any(p.requires_grad for p in task.parameters())
    assert list(task.spec.views) == list(weights.views) and list(task.spec.image_size) == list(weights.image_size)
    recorded = json.loads((path.parent / zoo.CHECK_FILE).read_text())["poses"]
    np.testing.assert_allclose(zoo.check_output(task), recorded, rtol=zoo.CHECK_RTOL, atol=zoo.CHECK_ATOL)
    # zoo show prints the rule from entry.json without torch: the file must say what the weights apply
    assert weights.online == task.online_rule().describe()
    card = (path.parent / "README.md").read_text()
    assert weights.sha256 in card and "python -m dlfd_lightning" in card  # the card says how it was made
    assert (path.parent / "config.yaml").is_file()


def test_the_zoo_is_small_and_every_subpackage_is_installed() -> None:
    files = [p for p in (REPO / "zoo").rglob("*") if p.is_file()]
    assert sum(p.stat().st_size for p in files) < 60e6
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "dlfd_lightning").rglob("__init__.py")}
    assert found | {"dlfd_lightning.zoo_files"} == listed


def test_a_flipped_byte_is_refused_by_load_and_by_zoo_verify(
    tiny_entry: zoo_registry.Weights, capsys: pytest.CaptureFixture[str]
) -> None:
    load_pretrained("tiny")  # intact: loads
    path = zoo.zoo_dir() / tiny_entry.file
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=rf"'tiny': {path} has sha256 [0-9a-f]{{64}}, the registry expects"):
        load_pretrained("tiny")
    with pytest.raises(SystemExit) as exc:
        main(["zoo", "verify", "tiny"])
    assert exc.value.code == 2 and "the registry expects" in capsys.readouterr().err


def test_a_zoo_entry_is_no_training_state_to_resume(
    tiny_entry: zoo_registry.Weights, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from helpers import QUICKSTART

    with pytest.raises(SystemExit) as exc:
        main(["fit", "--config", QUICKSTART, "--trainer.default_root_dir", str(tmp_path), "--ckpt_path", "zoo:tiny"])
    assert exc.value.code == 2
    assert "start from it with --model.init_args.init_from zoo:tiny" in capsys.readouterr().err


def test_missing_files_and_unknown_names_are_named(tiny_entry: zoo_registry.Weights) -> None:
    with pytest.raises(CheckpointError, match=r"the zoo has no entry 'nope'; it has \[.*'tiny'"):
        load_pretrained("zoo:nope")
    (zoo.zoo_dir() / tiny_entry.file).unlink()
    with pytest.raises(CheckpointError, match="is missing and the entry has no url"):
        load_pretrained("tiny")


def test_an_entry_with_only_a_url_is_downloaded_once_and_verified(
    tiny_entry: zoo_registry.Weights, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    shipped = zoo.zoo_dir() / tiny_entry.file
    remote = tmp_path / "remote" / "weights.safetensors"  # a file:// url: no network in tests
    remote.parent.mkdir()
    shipped.rename(remote)
    monkeypatch.setitem(zoo_registry.REGISTRY, "tiny", replace(tiny_entry, url=remote.as_uri()))
    cached = tmp_path / "cache" / "zoo" / tiny_entry.file
    assert zoo.verify("tiny") == cached and cached.is_file()
    remote.unlink()  # now served from the cache
    load_pretrained("tiny")

    cached.unlink()
    remote.write_bytes(b"not the weights")
    with pytest.raises(CheckpointError, match="the download of file://"):
        zoo.verify("tiny")
    assert list(cached.parent.iterdir()) == []  # the bad download left nothing under the entry's name


def test_the_file_is_checked_against_the_registrys_task_and_views(
    tiny_entry: zoo_registry.Weights, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(zoo_registry.REGISTRY, "tiny", replace(tiny_entry, views=("p2_left", "p1_left")))
    with pytest.raises(CheckpointError, match=r"built for views \['p1_left', 'p2_left'\].*registry says \['p2_left'"):
        load_pretrained("tiny")
    task_class = "dlfd_lightning.tasks.sequence.RecurrentTask"
    monkeypatch.setitem(zoo_registry.REGISTRY, "tiny", replace(tiny_entry, task_class=task_class))
    with pytest.raises(CheckpointError, match=r"holds a dlfd_lightning\.tasks\.regression\.CNNRegressionTask"):
        load_pretrained("tiny")


def test_a_model_of_features_names_the_entry_whose_encoder_wrote_them(
    tiny_entry: zoo_registry.Weights, tiny_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from dlfd_lightning.io.encoders import load_encoder
    from dlfd_lightning.tasks.sequence import RecurrentTask

    encoder = load_encoder("zoo:tiny")[0]
    features = {**TINY_SPEC, "feature_dim": encoder.feature_dim, "encoder_hash": encoder.identity}
    torch.manual_seed(2)
    head = RecurrentTask(head="gru", hidden=[4], dense=[4], spec=features)
    for parameter in head.head.parameters():  # not the zero start: the output depends on the frames
        torch.nn.init.normal_(parameter, std=0.5)
    _, digest = zoo.save_entry(head, zoo.zoo_dir() / "tiny_gru")
    gru = zoo_registry.Weights("tiny_gru", digest, "dlfd_lightning.tasks.sequence.RecurrentTask", tiny_entry.views, 1,
                      (24, 32), 1, "none: untrained", encoder="tiny")  # fmt: skip
    monkeypatch.setitem(zoo_registry.REGISTRY, "tiny_gru", gru)
    assert load_pretrained("tiny_gru").spec.encoder_hash == encoder.identity
    # its policy takes raw frames: they go through the named entry's encoder, as the cached features did
    from dlfd_lightning.data.dlfd.reader import read_trial

    trial = read_trial(tiny_root, 1, tiny_entry.views)
    poses, _ = stream_trial(Policy.from_pretrained("tiny_gru", root=tiny_root), trial)
    assert np.isfinite(poses).all() and poses.shape == (len(trial.arm2_pose), 1, 7)
    monkeypatch.setitem(zoo_registry.REGISTRY, "tiny_gru", replace(gru, encoder=None))
    with pytest.raises(CheckpointError, match="reads cached features but the registry names no encoder"):
        load_pretrained("tiny_gru")
    other = CNNRegressionTask(encoder={"backbone": "fcnn", "kwargs": {"widths": [4, 4]}}, spec=TINY_SPEC)
    _, other_digest = zoo.save_entry(other, zoo.zoo_dir() / "other")
    monkeypatch.setitem(zoo_registry.REGISTRY, "other", replace(tiny_entry, name="other", sha256=other_digest))
    monkeypatch.setitem(zoo_registry.REGISTRY, "tiny_gru", replace(gru, encoder="other"))
    with pytest.raises(CheckpointError, match=r"trained on the features of encoder .* but its encoder entry 'other'"):
        load_pretrained("tiny_gru")


def test_export_writes_an_entry_that_loads_as_the_checkpoint_predicts(
    tiny_entry: zoo_registry.Weights, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from helpers import save_task_checkpoint

    torch.manual_seed(1)
    task = CNNRegressionTask(encoder={"backbone": "fcnn", "kwargs": {"widths": [4, 8]}}, spec=TINY_SPEC)
    for parameter in task.head.parameters():  # not the zero start: the output depends on the weights
        torch.nn.init.normal_(parameter)
    ckpt = save_task_checkpoint(task, tmp_path / "task.ckpt")
    checkpoint = torch.load(ckpt, weights_only=True)
    checkpoint["dlfd_task_class"] = "dlfd_lightning.tasks.regression.CNNRegressionTask"
    checkpoint["pytorch-lightning_version"] = lightning.__version__  # what load_from_checkpoint reads
    torch.save(checkpoint, ckpt)
    main(["zoo", "export", str(ckpt), str(zoo.zoo_dir() / "tiny")])
    digest = capsys.readouterr().out.split("sha256 ")[1].strip()
    zoo_registry.REGISTRY["tiny"] = replace(tiny_entry, sha256=digest)
    loaded = load_pretrained("tiny")
    recorded = json.loads((zoo.zoo_dir() / "tiny" / zoo.CHECK_FILE).read_text())["poses"]
    np.testing.assert_allclose(zoo.check_output(loaded), recorded, rtol=1e-6)
    np.testing.assert_allclose(zoo.check_output(loaded), zoo.check_output(task.eval()), rtol=1e-6)
    # beside the weights, a starting entry.json with the task's facts, which reads back and renders a card
    entry_file = zoo.zoo_dir() / "tiny" / ENTRY_FILE
    started = read_entry_file(entry_file).weights
    assert started == replace(tiny_entry, data=started.data, online=task.online_rule().describe(), sha256=digest)
    render_card(read_entry_file(entry_file))
    # exported again into the folder, the author's fields stay and only the digest and the rule are rewritten
    written = json.loads(entry_file.read_text())
    written.update(data="my data", figures={"val/model/pos_mm": 0.5}, sha256="0" * 64, online="stale")
    entry_file.write_text(json.dumps(written))
    main(["zoo", "export", str(ckpt), str(zoo.zoo_dir() / "tiny")])
    again = read_entry_file(entry_file).weights
    assert (again.data, dict(again.figures)) == ("my data", {"val/model/pos_mm": 0.5})
    new_digest = capsys.readouterr().out.split("sha256 ")[1].strip()
    assert again.sha256 == new_digest == zoo.file_sha256(entry_file.with_name(zoo.WEIGHTS_FILE))
    assert again.online == started.online


def test_a_policy_from_the_zoo_streams_a_trial(tiny_entry: zoo_registry.Weights, tiny_root: Path) -> None:

    from dlfd_lightning.data.dlfd.reader import read_trial

    policy = Policy.from_pretrained("zoo:tiny", root=tiny_root)
    trial = read_trial(tiny_root, 1, tiny_entry.views)
    poses, stds = stream_trial(policy, trial)  # (T, 1, 7)
    assert stds is None and poses.shape == (len(trial.arm2_pose), 1, 7)
    # untrained, the entry is its baseline: the last command plus the last measured step
    expected = trial.arm2_next[:-1, 4:] + np.diff(trial.arm2_pose[:, 4:], axis=0)
    np.testing.assert_allclose(poses[1:, 0, 4:], expected, atol=1e-9)


@pytest.mark.slow  # pip installs the package, then a subprocess loads every entry
@pytest.mark.skipif(not ENTRIES, reason="the zoo has no entries yet")
def test_an_installed_package_finds_the_zoo_from_another_folder(tmp_path: Path) -> None:
    source, target = tmp_path / "source", tmp_path / "site"  # a copy: the build leaves its files in the source
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for part in ("dlfd_lightning", "zoo"):
        shutil.copytree(REPO / part, source / part, ignore=ignore)
    for part in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / part, source / part)
    pip = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation"]
    subprocess.run([*pip, "--target", str(target), str(source)], check=True, capture_output=True, timeout=300)
    # every entry loads by name and gives its recorded output; with the real data beside the repository, every
    # real entry re-measures its recorded validation figures, all in the installed copy
    code = f"""
import json, sys
import lightning.pytorch as pl, numpy as np, yaml
from pathlib import Path
from dlfd_lightning.io import zoo
from dlfd_lightning.io.pretrained import load_pretrained
from dlfd_lightning.io.zoo_cards import render_card
from dlfd_lightning.io.zoo_entry import ENTRY_FILE, read_entry_file
from dlfd_lightning.datamodules.dlfd import DLfDDataModule
real = Path({str(REAL_ROOT)!r})
for name in zoo.list_pretrained():
    task = load_pretrained(name)
    folder = zoo.zoo_dir() / name
    recorded = json.loads((folder / zoo.CHECK_FILE).read_text())["poses"]
    np.testing.assert_allclose(zoo.check_output(task), recorded, rtol=zoo.CHECK_RTOL, atol=zoo.CHECK_ATOL)
    if "_dlfd_" in name and (real / "Data").is_dir():
        data = yaml.safe_load((folder / "config.yaml").read_text())["data"]
        data["source"]["root"], data.setdefault("loader", {{}})["num_workers"] = str(real), 0
        datamodule = DLfDDataModule.from_config(data)
        trainer = pl.Trainer(logger=False, enable_progress_bar=False, enable_checkpointing=False, accelerator="cpu")
        measured = trainer.validate(task, datamodule=datamodule, verbose=False)[0]
        for key, value in zoo.get_weights(name).figures.items():
            if key.startswith("val/"):
                assert abs(measured[key] - value) <= 0.02 * value, (name, key, measured[key], value)
        print("re-measured", name)
print(zoo.zoo_dir())
"""
    env = {k: v for k, v in os.environ.items() if k != zoo.ZOO_DIR_VARIABLE} | {"PYTHONPATH": str(target)}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip().splitlines()[-1].startswith(str(target))
    if (REAL_ROOT / "Data").is_dir():
        assert done.stdout.count("re-measured") == len(REAL_ENTRIES)


@pytest.mark.slow  # an end-to-end fit of the command line: the slow tier
def test_fit_starts_from_a_zoo_entry_or_a_checkpoint_and_refuses_other_data_and_it_serves_as_encoder(
    tiny_root: Path,
    quickstart_state_ckpt: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from helpers import ONE_SHORT_EPOCH, QUICKSTART, cli_args, only

    source = quickstart_state_ckpt  # a quickstart fit on the quickstart's state, as the fits below
    folder = tmp_path / "zoo"
    monkeypatch.setenv(zoo.ZOO_DIR_VARIABLE, str(folder))
    main(["zoo", "export", str(source), str(folder / "start")])
    digest = capsys.readouterr().out.split("sha256 ")[1].strip()
    entry = zoo_registry.Weights(
        "start", digest, "dlfd_lightning.tasks.regression.CNNRegressionTask",
        ("p1_left", "p2_left"), 1, (24, 32), 1, "tiny synthetic",
    )  # fmt: skip
    monkeypatch.setitem(zoo_registry.REGISTRY, "start", entry)
    # the entry serves as an encoder too: the same encoder, so the same feature cache entries
    from dlfd_lightning.io.encoders import load_encoder

    assert load_encoder("zoo:start")[0].identity == load_encoder(source)[0].identity
    frozen = ("--optimizer", "torch.optim.SGD", "--optimizer.lr", "0.0")  # one epoch that changes nothing
    expected, _ = zoo.read_entry("start")
    for name, start in (("from_zoo", "zoo:start"), ("from_ckpt", str(source))):
        init = ("--model.init_args.init_from", start, *frozen, "--test_after_fit", "false")
        main(cli_args("fit", QUICKSTART, tiny_root, tmp_path, name, *ONE_SHORT_EPOCH, *init))
        started = torch.load(only(tmp_path / name, "last.ckpt"), weights_only=True)["state_dict"]
        assert started.keys() == expected.keys()
        batch_norm = ("running_mean", "running_var", "num_batches_tracked")  # updated by a training epoch
        for key, value in expected.items():  # weights and normalisation statistics: the entry's
            if not key.endswith(batch_norm):
                assert torch.equal(started[key], value), (name, key)
    with pytest.raises(SystemExit) as exc:
        other = ("--model.init_args.init_from", "zoo:start", "--data.windows.window", "2", "--test_after_fit", "false")
        main(cli_args("fit", QUICKSTART, tiny_root, tmp_path, "other", *ONE_SHORT_EPOCH, *other))
    assert exc.value.code == 2
    assert "built for other data (window: model 2, init_from zoo:start 1)" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # the same views in another order are other inputs
        swapped = ("--model.init_args.init_from", "zoo:start", "--data.source.views", "[p2_left, p1_left]")
        main(cli_args("fit", QUICKSTART, tiny_root, tmp_path, "swapped", *ONE_SHORT_EPOCH, *swapped))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert (
        "built for other data (views: model ['p2_left', 'p1_left'], init_from zoo:start ['p1_left', 'p2_left'])" in err
    )


@pytest.mark.slow  # each decodes (and the models of features encode) its validation trials in CI's fresh cache
@pytest.mark.parametrize("name", REAL_ENTRIES)
def test_a_real_entry_re_measures_its_recorded_validation_figures(name: str, real_root: Path) -> None:
    import lightning.pytorch as pl
    import yaml

    from dlfd_lightning.datamodules.dlfd import DLfDDataModule

    weights = zoo.get_weights(name)
    config = yaml.safe_load((zoo.zoo_dir() / name / "config.yaml").read_text())
    section = config["data"]
    section["source"]["root"], section.setdefault("loader", {})["num_workers"] = str(real_root), 0
    data = DLfDDataModule.from_config(section)
    assert tuple(data.views) == weights.views
    trainer = pl.Trainer(logger=False, enable_progress_bar=False, enable_checkpointing=False, accelerator="cpu")
    measured = trainer.validate(load_pretrained(name), datamodule=data, verbose=False)[0]
    recorded = {k: v for k, v in weights.figures.items() if k.startswith("val/")}
    assert recorded  # a real entry records its validation figures
    for key, value in recorded.items():
        assert measured[key] == pytest.approx(value, rel=0.02), key
