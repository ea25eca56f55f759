"""Shared fixtures: a tiny synthetic dataset in the d-lfd layout, the artefacts trained on it that several test
files read (each trained once per session), and the real dataset when it is present."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from dlfd_lightning.data.synthetic.dataset import write_synthetic_dataset

REPO = Path(__file__).resolve().parents[1]
REAL_ROOT = REPO.parent / "shared" / "d-lfd"
TINY_VIEWS = ("p1_left", "p2_left")


@pytest.hookimpl(tryfirst=True)
def pytest_configure(config: pytest.Config) -> None:
    """The fast tier on two worker processes (``-n 2`` in pyproject's addopts), the slow tier in this one.

    The slow tests start subprocesses of their own (DDP ranks on one port, cache builders, killed runs): two at a
    time would fight over the two cores and the port. ``-m slow`` (or ``-n 0``) runs everything here.
    """
    markers = str(config.getoption("markexpr", "") or "")
    if "slow" in markers and "not slow" not in markers and hasattr(config.option, "numprocesses"):
        config.option.numprocesses, config.option.dist = None, "no"


@pytest.fixture(scope="session", autouse=True)
def one_thread() -> Iterator[None]:
    """One torch thread in the test process: on tensors this small a second one only adds synchronisation (and,
    on a busy machine, oversubscription that slows every step many-fold: 100 LSTM steps take 4.5 s on two
    threads of an idle 2-core machine, 0.8 s on one). Subprocesses of the package keep torch's default."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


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
def quickstart_fit(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run folder of a one-short-epoch quickstart F-CNN fit on the tiny data (24x32 pixels, batch 8, no test
    after the fit): its ``last.ckpt`` and ``best.ckpt`` serve as encoder, start or source checkpoint. It reads
    the default state (Arm 2's pose and joints), the state the tests' data modules serve unless told otherwise.

    Trained once per session and shared by every test file: read-only, so a test writes its own runs, caches and
    altered checkpoints under a folder of its own (copy a file first to change it).
    """
    # imported here, not at the top: Lightning's logger propagates to the root logger (so to caplog) only when it
    # is first imported while pytest has a handler on the root, as it has during collection, not while conftest loads
    from helpers import ONE_SHORT_EPOCH, QUICKSTART, cli_args

    from dlfd_lightning.main import main

    work = tmp_path_factory.mktemp("quickstart_fit")
    default_state = ("--data.state.include_velocity", "false", "--data.state.command_history", "0")
    main(
        cli_args(
            "fit", QUICKSTART, tiny_root, work, "fcnn", *ONE_SHORT_EPOCH, *default_state, "--test_after_fit", "false"
        )
    )
    return work / "fcnn"


@pytest.fixture(scope="session")
def quickstart_ckpt(quickstart_fit: Path) -> Path:
    """The ``last.ckpt`` of :func:`quickstart_fit` (read-only)."""
    from helpers import only

    return only(quickstart_fit, "last.ckpt")


@pytest.fixture(scope="session")
def windowed_cnn_ckpt(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``last.ckpt`` of a one-short-epoch quickstart fit with a window of 3, 2 future commands and every kind
    of state field (the last step, 2 commands, Arm 1, the progress): what a streaming policy must rebuild sample
    by sample, and carry across a refused one (read-only)."""
    from helpers import ONE_SHORT_EPOCH, QUICKSTART, cli_args, only

    from dlfd_lightning.main import main

    work = tmp_path_factory.mktemp("windowed_cnn_fit")
    data = ("--data.windows.window", "3", "--data.windows.horizon", "2", "--data.state.command_history", "2")
    data += ("--data.state.include_velocity", "true", "--data.state.include_progress", "true")
    data += ("--data.state.include_arm1", "true")
    main(cli_args("fit", QUICKSTART, tiny_root, work, "cnn", *data, *ONE_SHORT_EPOCH, "--test_after_fit", "false"))
    return only(work / "cnn", "last.ckpt")


@pytest.fixture(scope="session")
def quickstart_state_ckpt(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``last.ckpt`` of the same quickstart fit on the quickstart's own state (Arm 2's last step and last 3
    commands besides its pose): the encoder of configs/synthetic's feature configs, whose copied fusion must fit
    that state (read-only)."""
    from helpers import ONE_SHORT_EPOCH, QUICKSTART, cli_args, only

    from dlfd_lightning.main import main

    work = tmp_path_factory.mktemp("quickstart_state_fit")
    main(cli_args("fit", QUICKSTART, tiny_root, work, "fcnn", *ONE_SHORT_EPOCH, "--test_after_fit", "false"))
    return only(work / "fcnn", "last.ckpt")


@pytest.fixture(scope="session")
def real_root() -> Path:
    """The real d-lfd copy beside the repository; tests that need it skip with the reason when it is absent."""
    if not (REAL_ROOT / "Data").is_dir():
        pytest.skip(f"the real d-lfd dataset is not at {REAL_ROOT} (CI provides it as ../shared/d-lfd)")
    return REAL_ROOT


@pytest.fixture(scope="session")
def tiny_lerobot(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """:func:`tiny_root` exported as a LeRobotDataset v3.0 by the package's exporter (read-only)."""
    from dlfd_lightning.apps.lerobot.export import export_dlfd

    return export_dlfd(tiny_root, tmp_path_factory.mktemp("lerobot") / "tiny", progress=False)


@pytest.fixture(scope="session")
def lerobot_fixture() -> Path:
    """The LeRobotDataset written by LeRobot 0.4.4 itself (d-lfd trials 1-3, two views); skipped when absent."""
    path = REPO.parent / "shared" / "lerobot" / "dlfd_mini_v30"
    if not (path / "meta" / "info.json").is_file():
        pytest.skip(f"the LeRobot-written fixture is not at {path} (CI provides it as ../shared/lerobot)")
    return path
