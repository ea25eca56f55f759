"""The one mechanism both settings tables use: flat names of earlier releases in and out of their groups."""

from __future__ import annotations

import dataclasses
import warnings

import pytest

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.settings import as_plain, flatten, group_flat

TABLE = {"root": ("source", "root"), "split_seed": ("split", "seed"), "window": ("windows", "window")}


@dataclasses.dataclass(frozen=True)
class Windows:
    window: int = 1
    horizon: tuple[int, ...] = (1,)


def test_a_flat_key_a_user_wrote_is_an_error_naming_each_grouped_key() -> None:
    flat = {"root": "r", "split_seed": 5, "split": {"trials": [1]}, "_x": 1}
    with pytest.raises(
        DatasetError, match=r"^the test: .*1\.0: write root as source\.root, split_seed as split\.seed \(see m\)$"
    ):
        group_flat(flat, TABLE, "the test", "m", DatasetError)


def test_the_flat_keys_the_package_wrote_move_into_their_groups() -> None:
    grouped = group_flat(
        {"root": "r", "split_seed": 5, "split": {"trials": [1]}, "_x": 1}, TABLE, "t", "m", strict=False
    )
    assert grouped == {"source": {"root": "r"}, "split": {"trials": [1], "seed": 5}, "_x": 1}


def test_a_grouped_mapping_passes_without_a_warning_and_a_dataclass_group_becomes_its_fields() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        grouped = group_flat({"windows": Windows(3), "other": 2}, TABLE, "the test", "m")
    assert grouped == {"windows": {"window": 3, "horizon": (1,)}, "other": 2}


def test_a_setting_given_twice_or_a_group_that_is_no_mapping_is_the_callers_error() -> None:
    with pytest.raises(DatasetError, match=r"the test: window and windows\.window are one setting"):
        group_flat({"window": 2, "windows": {"window": 3}}, TABLE, "the test", "m", DatasetError, strict=False)
    with pytest.raises(ValueError, match=r"source must be a mapping of settings, got 'r'"):
        group_flat({"root": "a", "source": "r"}, TABLE, "the test", "m", strict=False)


def test_flatten_is_the_inverse_and_reads_dotted_keys() -> None:
    flat = {"root": "r", "split_seed": 5, "window": 2, "other": 1}
    assert flatten(group_flat(flat, TABLE, "the test", "m", strict=False), TABLE) == flat
    assert flatten({"split.seed": 7, "windows": Windows(4)}, TABLE) == {
        "split_seed": 7,
        "window": 4,
        "windows.horizon": (1,),
    }


def test_plain_data_has_no_dataclass_or_tuple_left() -> None:
    assert as_plain({"w": Windows(2, (1, 5))}) == {"w": {"window": 2, "horizon": [1, 5]}}
