"""Module names of 0.x fail to import in 1.0 with a message that names where their names are now."""

from __future__ import annotations

import importlib

import pytest
from jsonargparse import ArgumentParser
from lightning.pytorch import Callback

from dlfd_lightning.core.moved import MOVED


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_module_name_fails_naming_a_module_that_exists(old: str) -> None:
    with pytest.raises(ModuleNotFoundError, match=rf"dlfd_lightning\.{old} was removed in 1\.0") as err:
        importlib.import_module(f"dlfd_lightning.{old}")
    named = str(err.value).partition("import from ")[2].split()[0]
    importlib.import_module(named)  # the first module the message names is real


def test_the_0_7_readme_imports_fail_with_the_new_module() -> None:
    with pytest.raises(ModuleNotFoundError, match=r"dlfd_lightning\.apps\.deploy\.policy"):
        from dlfd_lightning.policy import Policy  # noqa: F401


def test_a_module_that_never_existed_is_pythons_own_error() -> None:
    with pytest.raises(ModuleNotFoundError, match=r"^No module named 'dlfd_lightning\.nope'$"):
        importlib.import_module("dlfd_lightning.nope")


def test_a_config_class_path_under_an_old_name_fails_naming_the_new_module() -> None:
    parser = ArgumentParser(exit_on_error=False)
    parser.add_argument("--callback", type=Callback)
    old = '{"class_path": "dlfd_lightning.callbacks.PredictionWriter", "init_args": {"path": "out.csv"}}'
    with pytest.raises(Exception, match=r"dlfd_lightning\.training\.callbacks"):
        parser.instantiate(parser.parse_args([f"--callback={old}"]))
