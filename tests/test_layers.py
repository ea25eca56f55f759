"""The package's layering: no import reaches up a layer or closes a cycle, and the docs draw the same layers."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from dlfd_lightning.core import layers
from dlfd_lightning.core.layers import (
    LAYERS,
    cycles,
    import_graph,
    layer_of,
    package_root,
    rooms_on_disk,
    upward_imports,
)

PACKAGE = package_root()
REPO = PACKAGE.parent


def test_no_module_imports_from_a_layer_above_it() -> None:
    assert upward_imports(import_graph(PACKAGE)) == []


def test_the_import_graph_has_no_cycle() -> None:
    assert cycles(import_graph(PACKAGE)) == []


def test_every_module_is_in_a_layer_and_every_layer_exists() -> None:
    graph = import_graph(PACKAGE)
    held = {layer_of(module) for module in graph}  # raises for a module of no layer
    assert held == set(range(len(LAYERS)))
    for layer in LAYERS:
        for name in layer.modules:
            assert (PACKAGE / name).is_dir() or (PACKAGE / f"{name}.py").is_file(), (layer.name, name)


def test_the_graph_sees_imports_inside_functions_and_type_checking(tmp_path: Path) -> None:
    # a copy of two layers, with an import up a layer inside a function and a cycle through TYPE_CHECKING
    root = tmp_path / "dlfd_lightning"
    for folder in ("core", "tasks"):
        (root / folder).mkdir(parents=True)
        (root / folder / "__init__.py").write_text("")
    (root / "__init__.py").write_text("")
    (root / "core" / "a.py").write_text("def f():\n    from dlfd_lightning.tasks import b\n")
    (root / "core" / "c.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from dlfd_lightning.core.d import X\n"
    )
    (root / "core" / "d.py").write_text("import dlfd_lightning.core.c\nX = 1\n")
    (root / "tasks" / "b.py").write_text("from dlfd_lightning.core import a\n")
    graph = import_graph(root)
    assert upward_imports(graph) == ["dlfd_lightning.core.a (core) -> dlfd_lightning.tasks.b (tasks)"]
    assert sorted(cycles(graph)) == [
        "dlfd_lightning.core.a -> dlfd_lightning.tasks.b -> dlfd_lightning.core.a",
        "dlfd_lightning.core.c -> dlfd_lightning.core.d -> dlfd_lightning.core.c",
    ]


def test_a_module_of_no_layer_is_named() -> None:
    with pytest.raises(ValueError, match=r"dlfd_lightning\.attic is in no layer"):
        layer_of("dlfd_lightning.attic")


def test_the_architecture_doc_is_the_layer_list() -> None:
    # the doc's layer section is generated from LAYERS and the real graph: regenerate it when either changes
    spec = importlib.util.spec_from_file_location("make_architecture", REPO / "docs" / "make_architecture.py")
    assert spec is not None and spec.loader is not None
    make = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make)
    doc = (REPO / "docs" / "architecture.md").read_text()
    assert make.layer_section(import_graph(PACKAGE)) in doc, "run python docs/make_architecture.py"
    assert (REPO / "docs" / "architecture.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [line.removeprefix("### ").split(":")[0] for line in doc.splitlines() if line.startswith("### ")] == [
        f"{index + 1}. {layer.name}" for index, layer in enumerate(LAYERS)
    ]


def test_the_command_line_module_only_dispatches() -> None:
    graph = import_graph(PACKAGE)
    assert graph["dlfd_lightning.main"] == {
        "dlfd_lightning",  # --version: the package's own (both distributions carry it)
        "dlfd_lightning.core.cli_errors",
        "dlfd_lightning.core.errors",
        "dlfd_lightning.core.optional",  # what a runtime install lacks, in one line
        "dlfd_lightning.core.results",
        "dlfd_lightning.training.cli",
    }
    assert layers.LAYERS[-1].name == "entry"


def test_a_layer_with_rooms_keeps_each_job_in_its_subpackage() -> None:
    # apps/ and data/ are not halls: the folder listing names the jobs, and a new job gets a room of its own
    root = package_root()
    roomed = [layer for layer in LAYERS if layer.rooms]
    assert {layer.name for layer in roomed} == {"apps", "data"}
    for layer in roomed:
        assert rooms_on_disk(root, layer) == set(layer.rooms), layer.name
        flat = sorted(p.stem for p in (root / layer.modules[0]).glob("*.py") if p.stem != "__init__")
        assert len(flat) <= 12, (layer.name, flat)  # what the jobs share; a job's modules live in its room


# the tests of the repository as a whole (its configs, docs, installs) and of the entry layer stay at the top
REPOSITORY_TESTS = {
    "test_configs.py", "test_contributing.py", "test_doc_links.py", "test_layers.py", "test_main.py",
    "test_readme.py", "test_runtime_install.py",
}  # fmt: skip


def test_the_tests_mirror_the_package_layout() -> None:
    tests = REPO / "tests"
    assert {p.name for p in tests.glob("test_*.py")} == REPOSITORY_TESTS
    for path in sorted(tests.rglob("test_*.py")):
        folder = path.parent.relative_to(tests)
        if folder.parts:  # tests/data/dlfd/test_reader.py tests dlfd_lightning/data/dlfd/
            assert (PACKAGE / folder / "__init__.py").is_file(), f"{path.relative_to(REPO)}: no dlfd_lightning/{folder}"
