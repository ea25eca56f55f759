"""Shared fixtures: a tiny synthetic dataset in the d-lfd layout, and the real dataset when it is present."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from dlfd_lightning.data.synthetic import write_synthetic_dataset

REPO = Path(__file__).resolve().parents[1]
REAL_ROOT = REPO.parent / "shared" / "d-lfd"
TINY_VIEWS = ("p1_left", "p2_left")


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six synthetic trials of 20-30 samples with two views (read-only: copy before corrupting)."""
    return write_synthetic_dataset(
        tmp_path_factory.mktemp("synthetic") / "tiny", trials=6, seed=3, views=TINY_VIEWS, samples=(20, 30)
    )


@pytest.fixture
def tiny_copy(tiny_root: Path, tmp_path: Path) -> Path:
    """A private copy of the tiny dataset that a test may damage."""
    return Path(shutil.copytree(tiny_root, tmp_path / "copy"))


@pytest.fixture(scope="session")
def real_root() -> Path:
    """The real d-lfd copy beside the repository; tests that need it skip with the reason when it is absent."""
    if not (REAL_ROOT / "Data").is_dir():
        pytest.skip(f"the real d-lfd dataset is not at {REAL_ROOT} (CI provides it as ../shared/d-lfd)")
    return REAL_ROOT
