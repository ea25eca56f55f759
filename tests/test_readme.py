"""The README's Python example runs as written (on the tiny data, one short epoch)."""

from __future__ import annotations

import functools
import re
from pathlib import Path

import lightning.pytorch as pl
import pytest

REPO = Path(__file__).resolve().parents[1]


def _python_block(heading: str) -> str:
    text = (REPO / "README.md").read_text()
    section = text[text.index(f"## {heading}") :]
    block = re.search(r"\n\n((?:    .*\n|\n)+)", section)
    assert block is not None, f"README.md has no code block under {heading!r}"
    return "\n".join(line.removeprefix("    ") for line in block.group(1).splitlines())


@pytest.mark.slow
def test_the_readme_python_example_trains_and_loads_a_zoo_entry(
    tiny_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "synthetic").symlink_to(tiny_root)  # the example's root, in the folder it runs from
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DLFD_CACHE_DIR", str(tmp_path / "cache"))
    fast = functools.partial(pl.Trainer, fast_dev_run=True, enable_progress_bar=False, logger=False)
    monkeypatch.setattr(pl, "Trainer", fast)  # the example's 15 epochs: one batch here
    namespace: dict[str, object] = {}
    exec(_python_block("Python API"), namespace)
    assert namespace["model"].spec == namespace["data"].spec  # type: ignore[attr-defined]
    assert namespace["task"].spec.views == ("p1_left", "p2_left")  # type: ignore[attr-defined]
