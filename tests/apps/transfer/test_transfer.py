"""Transfer to new camera views: the view map, the retargeted model, the fine-tune modes and the command end to end."""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path

import pytest
import torch
import yaml
from conftest import TINY_VIEWS
from helpers import make_datamodule, only

from dlfd_lightning.apps.transfer.run import map_views, retarget, set_trainable
from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.data.synthetic.dataset import write_synthetic_dataset
from dlfd_lightning.datamodules.settings import group_settings
from dlfd_lightning.io import zoo, zoo_registry
from dlfd_lightning.main import main
from dlfd_lightning.tasks.kf_rmlp import KFRMLPTask
from dlfd_lightning.tasks.regression import CNNRegressionTask
from dlfd_lightning.tasks.sequence import RecurrentTask

SPEC = {"views": list(TINY_VIEWS), "window": 1, "image_size": [24, 32]}
DATA = {"views": list(TINY_VIEWS), "window": 1, "image_size": [24, 32], "batch_size": 8, "cache_workers": 0}
FIRST_CONV = "encoder.backbones.0.features.0.weight"


def tiny_task() -> CNNRegressionTask:
    """A tiny CNN whose output layer is not zero (an untrained one passes no gradient back to its encoder)."""
    torch.manual_seed(0)
    task = CNNRegressionTask(encoder={"backbone": "fcnn", "kwargs": {"widths": [4, 8]}}, spec=SPEC)
    with torch.no_grad():
        task.head.net[-1].weight.normal_(0.0, 0.3)
    return task


@pytest.fixture(scope="module")
def moved_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny data's trials seen from camera poses the default rig never shows."""
    return write_synthetic_dataset(
        tmp_path_factory.mktemp("moved") / "moved", trials=6, seed=3, views=TINY_VIEWS, samples=(20, 30),
        camera_offset=(25.0, 8.0, 10.0),
    )  # fmt: skip


@pytest.fixture
def source_entry(tiny_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """A zoo entry ``source`` (the tiny CNN with the tiny data's statistics) with a config of its data."""
    task = tiny_task()
    datamodule = make_datamodule(root=str(tiny_root), cache_dir=str(tmp_path / "cache"), **DATA)
    datamodule.prepare_data()
    datamodule.setup("fit")
    task.normalizer.load_stats(datamodule.statistics("last_command"))
    folder = tmp_path / "zoo"
    _, digest = zoo.save_entry(task, folder / "source")
    data = {**DATA, "root": str(tiny_root), "cache_dir": str(tmp_path / "cache"), "split_seed": 1}
    (folder / "source" / "config.yaml").write_text(yaml.safe_dump({"data": group_settings(data, strict=False)}))
    entry = zoo_registry.Weights(
        "source", digest, "dlfd_lightning.tasks.regression.CNNRegressionTask", TINY_VIEWS, 1, (24, 32), 1, "tiny"
    )
    monkeypatch.setenv(zoo.ZOO_DIR_VARIABLE, str(folder))
    monkeypatch.setitem(zoo_registry.REGISTRY, "source", entry)
    return "zoo:source"


# The view map --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "view_map", "expected"),
    [
        (["p1_left", "p2_left"], None, {"p1_left": "p1_left", "p2_left": "p2_left"}),
        (["p1_right", "p2_right"], {"p1_right": "p1_left", "p2_right": "p2_left"}, None),
        (["p2_left", "p1_left"], {"p2_left": "p1_left", "p1_left": "p2_left"}, None),  # the cameras swapped
    ],
)
def test_a_view_map_names_the_model_view_each_served_view_stands_in_for(
    data: list[str], view_map: dict[str, str] | None, expected: dict[str, str] | None
) -> None:
    assert map_views(TINY_VIEWS, data, view_map) == (expected or view_map)


@pytest.mark.parametrize(
    ("data", "view_map", "message"),
    [
        (["p2_left", "p1_left"], None, r"views \['p1_left', 'p2_left'\] \(in this order\); the data serves"),
        (["p1_right", "p2_right"], None, r"--view_map '\{p1_right: p1_left, p2_right: p2_left\}'"),
        (["p1_right", "p2_right"], {"p1_right": "p1_left"}, r"keys \['p1_right'\] must be the served views"),
        (["p1_right", "p2_right"], {"p1_right": "p1_left", "p2_right": "p3_left"}, r"\['p3_left'\] are not views"),
        (["p1_right", "p2_right"], {"p1_right": "p1_left", "p2_right": "p1_left"}, r"two served views map onto one"),
        (["p2_right", "p1_right"], {"p1_right": "p1_left", "p2_right": "p2_left"}, r"serve \['p1_right', 'p2_right'\]"),
    ],
)
def test_views_are_never_fed_to_a_model_silently(
    data: list[str], view_map: dict[str, str] | None, message: str
) -> None:
    with pytest.raises(CheckpointError, match=message):
        map_views(TINY_VIEWS, data, view_map)


def test_a_retargeted_model_keeps_its_weights_and_is_held_to_its_new_views(tiny_root: Path, tmp_path: Path) -> None:
    task = tiny_task().eval()
    moved = retarget(task, ["p2_right", "p1_right"]).eval()
    assert list(moved.spec.views) == moved.hparams["spec"]["views"] == ["p2_right", "p1_right"]
    assert list(task.spec.views) == list(TINY_VIEWS)  # the source is left as it was
    torch.testing.assert_close(zoo.check_output(moved), zoo.check_output(task), rtol=0, atol=0)
    swapped = make_datamodule(root=str(tiny_root), cache_dir=str(tmp_path), **{**DATA, "views": ["p2_left", "p1_left"]})
    retarget(task, ["p2_left", "p1_left"]).check_data_compatible(swapped)
    with pytest.raises(CheckpointError, match=r"views: model \['p1_left', 'p2_left'\], data \['p2_left', 'p1_left'\]"):
        task.check_data_compatible(swapped)
    with pytest.raises(CheckpointError, match="reads 2 views"):
        retarget(task, ["p1_left"])


# The fine-tune modes -------------------------------------------------------------------------------------


def trainable(task: torch.nn.Module) -> set[str]:
    return {name for name, p in task.named_parameters() if p.requires_grad}


def test_each_mode_trains_only_its_parts() -> None:
    task = tiny_task()
    everything = {name for name, _ in task.named_parameters()}
    assert set_trainable(task, "all") == sum(p.numel() for p in task.parameters()) and trainable(task) == everything
    set_trainable(task, "encoder")
    assert trainable(task) == {n for n in everything if n.startswith("encoder.")}
    set_trainable(task, "adapt")
    batch_norm = {f"{m}.{p}" for m, module in task.named_modules() if isinstance(module, torch.nn.BatchNorm2d)
                  for p in ("weight", "bias")}  # fmt: skip
    assert batch_norm and trainable(task) == batch_norm | {FIRST_CONV}
    with pytest.raises(ValueError, match="must be one of"):
        set_trainable(task, "head")


def test_modes_a_task_cannot_train_in_are_refused() -> None:
    features = {**SPEC, "feature_dim": 8, "encoder_hash": "0" * 64}
    gru = RecurrentTask(hidden=[4], dense=[4], spec=features)
    with pytest.raises(ValueError, match="no image encoder"):
        set_trainable(gru, "encoder")
    set_trainable(gru, "adapt")  # on features, the first layer is the fusion's over them
    assert trainable(gru) == {"fusion.image.0.weight", "fusion.image.0.bias"}
    with pytest.raises(ValueError, match="fine-tunes in mode 'all' only"):
        set_trainable(KFRMLPTask(hidden_sizes=[4], spec=features), "adapt")
    from dlfd_lightning.tasks.ensemble import EnsembleTask

    member = {"class_path": "dlfd_lightning.tasks.sequence.RecurrentTask", "init_args": {"hidden": [4], "dense": [4]}}
    with pytest.raises(ValueError, match="ensemble: it transfers zero-shot only"):
        set_trainable(EnsembleTask(member=member, members=2, spec=features), "all")


# The command end to end ----------------------------------------------------------------------------------


@pytest.mark.slow  # the command end to end: ten rows trained
def test_transfer_to_unseen_camera_poses_end_to_end(
    source_entry: str, moved_root: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    out = tmp_path / "transfer"
    args = ["transfer", "--from", source_entry, "--data.source.root", str(moved_root), "--k", "[1, 2]",
            "--max_epochs", "1", "--out", str(out), "--lr", "0.01"]  # fmt: skip
    main(args)
    with (out / "transfer.csv").open() as file:
        rows = list(csv.DictReader(file))
    names = [(r["model"], int(r["k"])) for r in rows]
    trained = [(n, k) for k in (1, 2) for n in ("scratch", "fine-tune adapt", "fine-tune encoder", "fine-tune all")]
    baselines = [("persistence", 0), ("constant_velocity", 0), ("last_command", 0)]
    assert names == [("zero-shot", 0), ("zero-shot, neutral calibration", 0), *trained, *baselines]
    table = (out / "transfer.md").read_text().splitlines()
    assert len(table) == 2 + len(rows) and table[0].startswith("| model | k trials | trained weights | val mm @1")
    assert (out / "transfer.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    by_name = {(r["model"], int(r["k"])): r for r in rows}
    zero, neutral = by_name[("zero-shot", 0)], by_name[("zero-shot, neutral calibration", 0)]
    # the baselines' rows are the zero-shot run's baselines, under the model's keys
    assert by_name[("last_command", 0)]["test/model/pos_mm"] == zero["test/last_command/pos_mm"]
    assert zero["test/model/pos_mm"] != zero["test/last_command/pos_mm"]
    # the new views' calibration reaches the model: replacing it by the training mean changes its output
    assert neutral["val/model/pos_mm"] != zero["val/model/pos_mm"]
    # k trials of the configured training trials, the smaller draw inside the larger
    one, two = (set(map(int, by_name[("scratch", k)]["trials"].split())) for k in (1, 2))
    assert len(one) == 1 and len(two) == 2 and one < two

    source, _ = zoo.read_entry("source")

    def changed(row: str) -> set[str]:
        state = torch.load(only(out / row, "best.ckpt"), weights_only=True)["state_dict"]
        moved = {k for k, v in source.items() if not k.endswith("num_batches_tracked") and not torch.equal(v, state[k])}
        return {k for k in moved if not k.endswith(("running_mean", "running_var"))}

    adapt = changed("fine-tune_adapt-k2")
    assert FIRST_CONV in adapt and all(k == FIRST_CONV or ".features." in k for k in adapt)  # BatchNorm and conv 1
    encoder = changed("fine-tune_encoder-k2")
    assert any(".features.3." in k for k in encoder) and all(k.startswith("encoder.") for k in encoder)
    assert {k.split(".")[0] for k in changed("fine-tune_all-k2")} >= {"encoder", "fusion", "head"}
    assert "normalizer.state_mean" in changed("scratch-k1")  # its statistics are its own trials'

    first = {p.name: p.read_text() for p in (out / "rows").iterdir()}
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="dlfd_lightning.apps.transfer.run"):
        main(args)  # a re-run keeps every finished row
    assert caplog.text.count("done in an earlier run") == len(trained) + 2
    assert {p.name: p.read_text() for p in (out / "rows").iterdir()} == first
    with pytest.raises(SystemExit) as exc:  # rows of another budget are not mixed into these
        main([*args, "--max_epochs", "2"])
    assert exc.value.code == 2


def test_the_command_refuses_unmapped_views_and_impossible_k(
    source_entry: str, moved_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["transfer", "--from", source_entry, "--data.source.root", str(moved_root), "--out", str(tmp_path / "out")]
    cases = [
        (["--data.source.views", "[p2_left, p1_left]"], "--view_map '{p2_left: p1_left, p1_left: p2_left}'"),
        (["--k", "[1, 99]"], "each k must lie in [1, "),
        (["--view_map", "[p1_left]"], "--view_map takes a mapping"),
        (["--k", "three"], "--k takes a list of whole numbers"),
    ]
    for extra, message in cases:
        with pytest.raises(SystemExit) as exc:
            main([*base, *extra])
        assert exc.value.code == 2, extra
        assert message in capsys.readouterr().err, extra
    # mapped explicitly, the swapped cameras are served, zero-shot
    swap = ["--data.source.views", "[p2_left, p1_left]", "--view_map", "{p2_left: p1_left, p1_left: p2_left}"]
    swap += ["--k", "[]"]
    main([*base, *swap])
    rows = json.loads((tmp_path / "out" / "rows" / "zero-shot-k0.json").read_text())
    assert rows["figures"]["val/model/pos_mm"] > 0


def test_a_checkpoint_transfers_with_the_data_settings_it_was_trained_with(
    quickstart_fit: Path, moved_root: Path, tmp_path: Path
) -> None:
    source = only(quickstart_fit, "best.ckpt")
    out = tmp_path / "from_ckpt"
    main(["transfer", "--from", str(source), "--data.source.root", str(moved_root), "--k", "[]", "--out", str(out)])
    settings = json.loads((out / "settings.json").read_text())["data"]
    assert settings["image_size"] == [24, 32] and settings["root"] == str(moved_root)  # the checkpoint's, then ours
    assert json.loads((out / "rows" / "zero-shot-k0.json").read_text())["figures"]["test/model/pos_mm"] > 0


# On the real data ----------------------------------------------------------------------------------------

# zoo/README.md's zero-shot row of the p1_left -> p2_left transfer: validation, mean position error mm by step
ZERO_SHOT_P1_TO_P2 = {"val/model/pos_mm": 0.01164, "val/model/pos_mm@10": 0.2560, "val/model/pos_mm@25": 0.8294}


@pytest.mark.slow  # the command end to end on the real data
@pytest.mark.real_data
def test_zero_shot_transfer_to_another_camera_re_measures_its_recorded_figures(real_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "p1_to_p2"
    main(["transfer", "--from", "zoo:fcnn_dlfd_p1", "--data.source.views", "[p2_left]",
          "--view_map", "{p2_left: p1_left}", "--data.source.root", str(real_root),
          "--k", "[]", "--out", str(out)])  # fmt: skip
    figures = json.loads((out / "rows" / "zero-shot-k0.json").read_text())["figures"]
    for key, recorded in ZERO_SHOT_P1_TO_P2.items():
        assert figures[key] == pytest.approx(recorded, rel=0.02), key
    assert figures["val/model/pos_mm@25"] < figures["val/last_command/pos_mm@25"]  # still below the bar
