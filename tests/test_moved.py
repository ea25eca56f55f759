"""The modules of 0.7 keep importing under their old names for one version, with a DeprecationWarning."""

from __future__ import annotations

import importlib
import sys
import warnings

import pytest
from jsonargparse import ArgumentParser
from lightning.pytorch import Callback

from dlfd_lightning.core.moved import MOVED


@pytest.fixture(autouse=True)
def _fresh_aliases() -> None:
    # an alias imported once is cached in sys.modules and would not warn again
    for old in MOVED:
        sys.modules.pop(f"dlfd_lightning.{old}", None)


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_module_warns_and_serves_the_new_modules_names(old: str) -> None:
    with pytest.warns(DeprecationWarning, match=rf"dlfd_lightning\.{old} moved to dlfd_lightning\.{MOVED[old][0]}"):
        alias = importlib.import_module(f"dlfd_lightning.{old}")
    for target in MOVED[old]:
        module = importlib.import_module(f"dlfd_lightning.{target}")
        public = getattr(module, "__all__", [n for n in vars(module) if not n.startswith("_")])
        for name in public:
            assert getattr(alias, name) is getattr(module, name), f"{old}.{name}"


def test_the_names_the_0_7_readme_imported_are_the_new_objects() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from dlfd_lightning.policy import Measurement, Policy
        from dlfd_lightning.zoo import REGISTRY, load_pretrained
    from dlfd_lightning import Measurement as M
    from dlfd_lightning import Policy as P
    from dlfd_lightning import load_pretrained as lp
    from dlfd_lightning.io.zoo_registry import REGISTRY as R

    assert (Measurement, Policy, load_pretrained, REGISTRY) == (M, P, lp, R)


def test_a_name_no_new_module_has_is_an_attribute_error_naming_the_move() -> None:
    with pytest.warns(DeprecationWarning):
        alias = importlib.import_module("dlfd_lightning.checkpoints")
    with pytest.raises(AttributeError, match=r"moved to dlfd_lightning\.io\.checkpoints.*no 'nope'"):
        alias.nope  # noqa: B018


def test_a_config_class_path_under_an_old_name_still_instantiates() -> None:
    parser = ArgumentParser()
    parser.add_argument("--callback", type=Callback)
    old = '{"class_path": "dlfd_lightning.callbacks.PredictionWriter", "init_args": {"path": "out.csv"}}'
    with pytest.warns(DeprecationWarning, match="dlfd_lightning.callbacks moved"):
        callback = parser.instantiate(parser.parse_args([f"--callback={old}"])).callback
    assert type(callback).__module__ == "dlfd_lightning.training.callbacks"
