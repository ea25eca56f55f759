"""The zoo's entry.json files: the registry's one source, checked field by field; the cards rendered from them;
the verbs that read them run without torch."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from helpers import REPO

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.metric_names import step_key
from dlfd_lightning.io import zoo_registry
from dlfd_lightning.io.zoo_cards import CARD_FILE, render_card
from dlfd_lightning.io.zoo_entry import ENTRY_FILE, WEIGHTS_FILE, read_entry_file
from dlfd_lightning.main import main

ZOO = REPO / "zoo"
ENTRIES = sorted(p.parent.name for p in ZOO.glob(f"*/{ENTRY_FILE}"))
SOURCE = "gru_dlfd_p1"  # a feature model with a figures table: most fields in use


def test_every_folder_of_the_zoo_is_an_entry_and_every_entry_is_registered() -> None:
    with_weights = {p.parent.name for p in ZOO.glob(f"*/{WEIGHTS_FILE}")}
    assert with_weights == set(ENTRIES) == set(zoo_registry.REGISTRY) and len(ENTRIES) >= 9


@pytest.mark.parametrize("name", ENTRIES)
def test_every_card_is_what_its_entry_renders(name: str) -> None:
    entry = read_entry_file(ZOO / name / ENTRY_FILE)
    card = (ZOO / name / CARD_FILE).read_text()
    assert card == render_card(entry), f"zoo/{name}/README.md is not what its entry.json renders: run zoo card"
    # the facts the card states are the registry's: its sha256, and the model's figures with 4 digits
    assert f"sha256 `{entry.weights.sha256}`" in card
    if entry.card.table is not None and "val" in entry.card.table.stages:
        assert f"{entry.weights.figures['val/model/pos_mm']:#.4g}" in card


def test_the_zoo_index_states_each_entrys_figures_as_its_entry_json() -> None:
    index = {line.split("]")[0].removeprefix("| ["): line for line in (ZOO / "README.md").read_text().splitlines()
             if line.startswith("| [")}  # fmt: skip
    assert sorted(index) == ENTRIES
    for name in ENTRIES:
        weights = zoo_registry.get_weights(name)
        last = step_key("pos_mm", weights.horizon)
        headline = ["val/model/pos_mm", f"val/model/{last}", "val/last_command/pos_mm", "test/model/pos_mm"]
        for key in (k for k in headline if k in weights.figures):
            assert f"{weights.figures[key]:#.4g}" in index[name], (name, key)


def _write(folder: Path, data: dict[str, Any], entry: str | None = None) -> Path:
    """``data`` as ``folder/<entry>/entry.json`` (by default the folder of its name)."""
    path = folder / (entry or data["name"]) / ENTRY_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))
    return path


def _source() -> dict[str, Any]:
    return json.loads((ZOO / SOURCE / ENTRY_FILE).read_text())


def test_the_registry_is_read_from_the_zoo_folders_files(tmp_path: Path) -> None:
    data = _source() | {"name": "other", "window": 3, "views": ["p2_left"], "url": "https://example.org/w"}
    _write(tmp_path, data)
    (tmp_path / "not_an_entry").mkdir()  # a folder without entry.json is no entry
    entries = zoo_registry.read_entries(tmp_path)
    assert list(entries) == ["other"]
    weights = entries["other"].weights
    assert (weights.window, weights.views, weights.image_size, weights.url) == (3, ("p2_left",), (61, 78), data["url"])
    assert dict(weights.figures) == data["figures"] and weights.encoder == "fcnn_dlfd_p1"
    assert entries["other"].card.table is not None and entries["other"].card.table.steps == (1, 10, 25)


def _edit(data: dict[str, Any], key: str, value: Any) -> None:
    """Set (or, for ...: delete) a dotted field."""
    *parents, last = key.split(".")
    for part in parents:
        data = data[part]
    if value is ...:
        del data[last]
    else:
        data[last] = value


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("sha256", ..., "field 'sha256' is missing"),
        ("sha256", "89FA" * 16, "field 'sha256' must be a sha256"),
        ("window", "10", "field 'window' must be an integer, not a string"),
        ("window", True, "field 'window' must be an integer, not a boolean"),
        ("image_size", [61], "field 'image_size' must be a list of two integers"),
        ("views", "p1_left", "field 'views' must be a list of strings"),
        ("figures", {"val/model/pos_mm": "0.01"}, "field 'figures' must be an object of numbers"),
        ("online", ..., "field 'online' is missing"),
        ("encodr", "fcnn_dlfd_p1", "field 'encodr' is not a field of a zoo entry"),
        ("card.rows", [["input"]], r"field 'card.rows' must be a list of \[string, string\] lists"),
        ("card.table.blod", "model", "field 'card.table.blod' is not a field"),
        ("card.table.steps", [1, 5], "field 'card.table.rows' needs the figure 'val/model/pos_mm@5'"),
        ("card.table.figures", {"val/model/pos_mm": 0.5}, "field 'card.table.figures' repeats 'val/model/pos_mm'"),
        ("card.made_with", ..., "field 'card.made_with' is missing"),
        ("name", "gru_dlfd_p2", "field 'name' is 'gru_dlfd_p2', but the entry's folder is 'gru_dlfd_p1'"),
    ],
)
def test_a_wrong_field_is_named_with_its_file(tmp_path: Path, key: str, value: Any, message: str) -> None:
    data = _source()
    _edit(data, key, value)
    path = _write(tmp_path, data, SOURCE)  # in its own folder: a name edited is another folder's
    with pytest.raises(CheckpointError, match=f"^{path}: {message}"):
        read_entry_file(path)


def test_markdown_fields_take_a_string_or_its_lines(tmp_path: Path) -> None:
    data = _source()
    data["card"]["summary"] = "\n".join(data["card"]["summary"])
    assert read_entry_file(_write(tmp_path, data)) == read_entry_file(ZOO / SOURCE / ENTRY_FILE)


def test_zoo_card_rewrites_a_card_edited_by_hand_and_only_that(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    for name in ("fcnn_dlfd_p1", SOURCE):
        shutil.copytree(ZOO / name, tmp_path / name, ignore=shutil.ignore_patterns(WEIGHTS_FILE))
    card = tmp_path / SOURCE / CARD_FILE
    shipped = card.read_text()
    card.write_text(shipped.replace("0.8075", "0.7"))  # a figure edited in the card, not in entry.json
    monkeypatch.setenv(zoo_registry.ZOO_DIR_VARIABLE, str(tmp_path))
    main(["zoo", "card"])
    assert card.read_text() == shipped
    assert capsys.readouterr().out == f"2 cards, 1 rewritten\n  {card}\n"
    main(["zoo", "card", "fcnn_dlfd_p1"])
    assert capsys.readouterr().out == "1 cards, 0 rewritten\n"


TORCH_FREE = """
import sys
for name in ("torch", "lightning", "safetensors"):  # what a deployment install may lack: importing them fails
    sys.modules[name] = None
from dlfd_lightning.main import main
for args in (["zoo", "list"], ["zoo", "show", "gru_dlfd_p1"], ["zoo", "verify", "gru_dlfd_p1"]):
    main(args)
    print("---")
"""


def test_zoo_list_show_and_verify_run_without_torch() -> None:
    env = os.environ | {"PYTHONPATH": str(REPO), zoo_registry.ZOO_DIR_VARIABLE: str(ZOO)}
    done = subprocess.run([sys.executable, "-c", TORCH_FREE], env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    listed, shown, verified, _ = done.stdout.split("---\n")
    assert [line.split()[0] for line in listed.splitlines()] == ENTRIES
    assert "gru_dlfd_p1                  RecurrentTask      views ['p1_left'] window 10 horizon 25 features" in listed
    weights = zoo_registry.get_weights("gru_dlfd_p1")
    assert f"sha256       {weights.sha256}\n" in shown
    assert f"online       {weights.online}\n" in shown and weights.online
    assert verified == f"gru_dlfd_p1: ok, {ZOO / weights.file}\n"
