"""Every config under configs/ runs one fast_dev_run fit through the real CLI on the tiny synthetic data.

The configs are globbed, so a new one is covered without touching this file. Only what the tiny data cannot
satisfy is overridden (root, caches, output folder, trial lists, image size, batch size); everything else, the
model above all, is the config's own. Configs whose model reads cached features (e.g. a RecurrentTask without
a backbone) get the encoder checkpoint of a one-epoch F-CNN fit, made once per module.

The fast tier fits one config of each task family (``FAST``); the others, each another backbone, data set or
horizon of one of those families, are fitted in the slow tier (``python -m pytest -m slow``).
"""

from __future__ import annotations

import importlib
import inspect
import math
import re
from pathlib import Path
from typing import Any

import pytest
import yaml
from helpers import ONE_SHORT_EPOCH, QUICKSTART, REPO

from dlfd_lightning.datamodules.settings import flatten_settings
from dlfd_lightning.main import main

# fit configs; configs/benchmark holds benchmark configs (tests/apps/benchmark/test_benchmark.py)
CONFIGS = sorted(p for p in (REPO / "configs").rglob("*.yaml") if p.parent.name != "benchmark")
# the configs the fast tier fits: one of each task family (see family()); the others are marked slow
FAST = {
    "quickstart.yaml",
    "synthetic/cnn_ensemble.yaml",
    "synthetic/gru.yaml",
    "synthetic/gru_ensemble.yaml",
    "synthetic/kf_rmlp.yaml",
}
# the smallest size every built-in backbone takes (AlexNet, VGG19 and GoogLeNet need 32x32)
IMAGE_SIZE = "[32, 40]"
# the tiny data has 6 trials: explicit lists replace whatever split or trial subset a config sets
SPLIT = (
    *("--data.split.train_trials", "[1, 2, 3]"),
    *("--data.split.val_trials", "[4]", "--data.split.test_trials", "[5, 6]"),
)


def reads_features(config: Path) -> bool:
    """Whether the config's model learns from cached encoder features (it then needs data.encoder_ckpt).

    Such a task has no image backbone of its own: RecurrentTask without ``encoder.backbone``, KFRMLPTask (which
    has no encoder); a CNN task's backbone defaults to the F-CNN. An ensemble reads what its member reads.
    """
    model: dict[str, Any] = yaml.safe_load(config.read_text())["model"]
    if str(model["class_path"]).endswith(".EnsembleTask"):
        model = model["init_args"]["member"]
    module, _, name = str(model["class_path"]).rpartition(".")
    task = getattr(importlib.import_module(module), name)
    init = model.get("init_args") or {}
    declared = inspect.signature(task).parameters.get("encoder")
    default = declared.default.backbone if declared is not None else None
    return (init.get("encoder") or {}).get("backbone", default) is None


def family(config: Path) -> str:
    """The config's task class, with its members' class for an ensemble (``EnsembleTask[RecurrentTask]``)."""
    model: dict[str, Any] = yaml.safe_load(config.read_text())["model"]
    name = str(model["class_path"]).rpartition(".")[2]
    if name == "EnsembleTask":
        name += f"[{str(model['init_args']['member']['class_path']).rpartition('.')[2]}]"
    return name


def name_of(config: Path) -> str:
    return str(config.relative_to(REPO / "configs"))


def tiny_args(config: Path | str, root: Path, cache: Path, out: Path, *extra: str) -> list[str]:
    return [
        "fit",
        "--config",
        str(config),
        "--data.source.root",
        str(root),
        "--data.loader.cache_dir",
        str(cache),
        "--data.loader.cache_workers",
        "0",
        "--data.loader.num_workers",
        "0",
        "--data.synthetic.trials",
        "0",
        "--data.frames.image_size",
        IMAGE_SIZE,
        "--data.loader.batch_size",
        "2",
        *SPLIT,
        "--trainer.default_root_dir",
        str(out),
        "--trainer.enable_progress_bar",
        "false",
        "--test_after_fit",
        "false",
        *extra,
    ]


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One frame and feature cache for the module: every config decodes the same tiny videos at one size."""
    return tmp_path_factory.mktemp("config_cache")


@pytest.fixture(scope="module")
def encoder_ckpt(tiny_root: Path, cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The last.ckpt of a one-epoch quickstart F-CNN fit on the tiny data at IMAGE_SIZE."""
    out = tmp_path_factory.mktemp("config_encoder")
    main(tiny_args(QUICKSTART, tiny_root, cache, out, *ONE_SHORT_EPOCH))
    return next(out.rglob("last.ckpt"))


@pytest.fixture(scope="module")
def zoo_encoder_ckpt(tiny_root: Path, cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The last.ckpt of a one-epoch fit, on the tiny data, of the recipe of zoo entry fcnn_dlfd_p1 (best.yaml on
    p1_left): what a config whose encoder is that entry reads on the tiny data (its fusion fits that state)."""
    out = tmp_path_factory.mktemp("zoo_encoder")
    config = REPO / "zoo" / "fcnn_dlfd_p1" / "config.yaml"
    main(tiny_args(config, tiny_root, cache, out, *ONE_SHORT_EPOCH, "--test_after_fit", "false"))
    return next(out.rglob("last.ckpt"))


@pytest.fixture(scope="module")
def default_state_encoder_ckpt(tiny_root: Path, cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quickstart F-CNN of ``encoder_ckpt`` fitted on the default state (Arm 2's pose and joints alone): the
    encoder of a config that keeps that state (configs/dlfd/fcnn.yaml's, which configs/dlfd/kf_rmlp.yaml reads)."""
    out = tmp_path_factory.mktemp("default_state_encoder")
    state = ("--data.state.include_velocity", "false", "--data.state.command_history", "0")
    main(tiny_args(QUICKSTART, tiny_root, cache, out, *ONE_SHORT_EPOCH, *state))
    return next(out.rglob("last.ckpt"))


def encoder_fixture(config: Path) -> str:
    """The fixture of the encoder a feature config runs on: the zoo recipe's for a config naming a zoo entry,
    the quickstart's for a synthetic config (their commands give its best.ckpt, and a copied fusion must fit
    its state), else the same F-CNN on the default state (a real-data config reads configs/dlfd/fcnn.yaml's)."""
    named = str(flatten_settings(yaml.safe_load(config.read_text())["data"]).get("encoder_ckpt") or "")
    if named.startswith("zoo:"):
        return "zoo_encoder_ckpt"
    return "encoder_ckpt" if config.parent.name == "synthetic" else "default_state_encoder_ckpt"


def test_configs_are_found() -> None:
    names = {str(p.relative_to(REPO / "configs")) for p in CONFIGS}
    assert {"quickstart.yaml", "dlfd/fcnn.yaml", "dlfd/vgg19.yaml", "synthetic/gru.yaml"} <= names


def test_the_fast_tier_fits_a_config_of_every_task_family() -> None:
    fast = [p for p in CONFIGS if name_of(p) in FAST]
    assert len(fast) == len(FAST), f"FAST names configs that are gone: {FAST - {name_of(p) for p in fast}}"
    assert {family(p) for p in fast} == {family(p) for p in CONFIGS}


@pytest.mark.parametrize("config", CONFIGS, ids=[str(p.relative_to(REPO / "configs")) for p in CONFIGS])
def test_every_config_keeps_best_ckpt_and_the_newest_epoch_as_last_ckpt(config: Path) -> None:
    """Resuming from last.ckpt must resume the newest epoch: Lightning 2.6's save_last copies the best one instead."""
    callbacks = yaml.safe_load(config.read_text())["trainer"].get("callbacks") or []
    checkpoints = [c.get("init_args") or {} for c in callbacks if c["class_path"].endswith(".ModelCheckpoint")]
    assert checkpoints, "a config without checkpoints leaves nothing to test or resume"
    assert not any(c.get("save_last") for c in checkpoints)
    best = checkpoints[0]  # the trainer's checkpoint_callback: the best weights, which test_after_fit scores
    assert best.get("monitor") and best.get("filename") == "best" and best.get("save_top_k", 1) == 1
    newest = [c for c in checkpoints if c.get("filename") == "last" and c.get("monitor") is None]
    assert len(newest) == 1 and newest[0].get("save_top_k", 1) == 1


@pytest.mark.parametrize(
    "config", [pytest.param(p, id=name_of(p), marks=() if name_of(p) in FAST else pytest.mark.slow) for p in CONFIGS]
)
def test_config_runs_a_fast_dev_run_fit(
    config: Path,
    tiny_root: Path,
    cache: Path,
    request: pytest.FixtureRequest,
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
) -> None:
    # one training, validation and test batch each; the config's own test_after_fit prints the test table
    extra: tuple[str, ...] = ("--trainer.fast_dev_run", "true", "--test_after_fit", "true")
    if reads_features(config):
        # requested only here, so a run of the CNN configs alone trains no encoder
        extra += ("--data.frames.encoder_ckpt", str(request.getfixturevalue(encoder_fixture(config))))
    with caplog.at_level("INFO"):
        main(tiny_args(config, tiny_root, cache, tmp_path / "out", *extra))
    # the table of horizon step 1 (a config with a horizon prints one per reported step)
    title = re.search(r"test trials(, horizon step 1)?: paper metrics", caplog.text)
    assert title is not None, "no test table"
    table = caplog.text[title.start() :].splitlines()
    rows = {line.split()[0]: line.split()[1:] for line in table[2:6]}
    assert list(rows) == ["model", "persistence", "constant_velocity", "last_command"]
    for name, cells in rows.items():
        values = [float(c) for c in cells[:6]]  # MAE, AE, MSE, E>0.01, mm, degrees
        assert all(math.isfinite(v) and v >= 0 for v in values), (name, cells)
        assert values[0] >= values[1] > 0, (name, cells)  # the largest error bounds the mean one
