import csv
import json
from pathlib import Path

import pytest

from dlfd_lightning.apps.runs import claim, markdown_table, newest, read_row, write_csv, write_row
from dlfd_lightning.core.errors import DatasetError


def test_a_claimed_folder_resumes_under_its_settings_and_refuses_others(tmp_path: Path) -> None:
    out = tmp_path / "out"
    claim(out, "settings.json", {"data": {"root": Path("/d")}, "ks": [1]}, "a sweep", grows=("ks",))
    assert json.loads((out / "settings.json").read_text()) == {"data": {"root": "/d"}, "ks": [1]}
    write_row(out, "a-k1", {"name": "a", "k": 1})
    claim(out, "settings.json", {"data": {"root": "/d"}, "ks": [1, 3]}, "a sweep", grows=("ks",))  # adds rows
    assert read_row(out, "a-k1") == {"name": "a", "k": 1} and read_row(out, "b-k1") is None
    with pytest.raises(DatasetError, match=r"holds a sweep measured with other data \(see .*settings.json\)"):
        claim(out, "settings.json", {"data": {"root": "/e"}, "ks": [1]}, "a sweep", grows=("ks",))


def test_tables_are_written_as_before(tmp_path: Path) -> None:
    write_csv(tmp_path / "t.csv", ["model", "x"], [["a", 1.5], ["b", ""]])
    with (tmp_path / "t.csv").open(newline="") as file:
        assert list(csv.reader(file)) == [["model", "x"], ["a", "1.5"], ["b", ""]]
    assert markdown_table(["model", "x"], [["a", "1"]]) == ["| model | x |", "|---|---|", "| a | 1 |"]
    assert newest(tmp_path, "t.csv") == tmp_path / "t.csv" and newest(tmp_path, "none") is None
