"""The fault corpus: what goes wrong in real use, the message each fault must give, and what must survive it.

Faults covered here: a truncated MAT file, a view missing from one trial, a config value of the wrong type,
a full disk while the cache is written, SIGINT and SIGKILL during a cache build (real signals to a real build
process), and two processes building the same cache at once. Covered next to the code they exercise:

- corrupted or truncated video: ``tests/data/test_frames.py`` (``test_truncated_file``, ``test_unreadable_video``)
  and ``tests/data/dlfd/test_reader.py`` (``test_video_problems_are_named``);
- malformed MAT files, NaN and Inf rows: ``tests/data/dlfd/test_reader.py`` (``test_nan_is_refused``,
  ``test_inf_is_refused``, ``test_unexpected_mat_structure_is_refused``,
  ``test_a_mat_file_without_a_1_by_n_data_cell_array_names_what_it_found``);
- a view that no trial has, unknown options: ``tests/test_main.py`` (``test_user_mistakes_get_one_clear_message``);
- a corrupted checkpoint: ``tests/io/test_checkpoints.py``
  (``test_a_corrupted_checkpoint_gets_the_same_clear_message_at_every_entry_point``);
- a crash in the middle of an entry, leftovers of killed builds: ``tests/data/test_frames.py``
  (``test_crash_mid_write_leaves_nothing``, ``test_killed_build_leftovers_are_ignored_then_cleaned``).
"""

from __future__ import annotations

import errno
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from helpers import QUICKSTART
from slow_store import SHAPE, SlowStore, computed, stalled

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.files import TEMP_MARKER
from dlfd_lightning.data.dlfd.reader import read_trial
from dlfd_lightning.main import main

TESTS = Path(__file__).resolve().parents[1]
ENTRIES = 6


def _builder(root: Path, log: Path, count: int, delay: float, stall: int | None = None) -> subprocess.Popen[str]:
    """A separate process building ``count`` slow entries into ``root`` (stalling half way through ``stall``)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(TESTS), os.environ.get("PYTHONPATH")) if p)}
    args = [sys.executable, str(TESTS / "slow_store.py"), str(root), str(log), str(count), str(delay)]
    args += [str(stall)] if stall is not None else []
    return subprocess.Popen(args, env=env, stderr=subprocess.PIPE, text=True)


def _wait_for(condition: Callable[[], bool], timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {condition}")
        time.sleep(0.02)


def _entries(root: Path) -> dict[int, np.ndarray]:
    """Every finished entry of a SlowStore folder by index, read from disk."""
    out = {}
    for path in root.glob("entry*.npy"):
        if TEMP_MARKER not in path.name:
            out[int(path.name.split("-")[0].removeprefix("entry"))] = np.load(path)
    return out


def _temps(root: Path) -> list[Path]:
    return [p for p in root.iterdir() if TEMP_MARKER in p.name]


def _assert_complete(entries: dict[int, np.ndarray]) -> None:
    """Each entry is whole: every element holds its index (a half-written one has zeros in its second half)."""
    for index, array in entries.items():
        assert array.shape == SHAPE
        np.testing.assert_array_equal(array, np.full(SHAPE, index, dtype=np.float32))


def _killed_mid_build(tmp_path: Path, sig: int) -> tuple[Path, Path, subprocess.Popen[str]]:
    """A build of ENTRIES slow entries, sent ``sig`` while its third entry is half written."""
    root, log = tmp_path / "cache", tmp_path / "computed.log"
    builder = _builder(root, log, ENTRIES, delay=0.0, stall=2)
    _wait_for(stalled(log).exists)  # entries 0 and 1 done, entry 2 half written and waiting
    builder.send_signal(sig)
    builder.communicate(timeout=60)
    return root, log, builder


@pytest.mark.slow  # starts cache-builder processes
def test_sigkill_during_a_cache_build_leaves_only_whole_entries_and_the_next_build_finishes(tmp_path: Path) -> None:
    root, log, builder = _killed_mid_build(tmp_path, signal.SIGKILL)
    assert builder.returncode == -signal.SIGKILL
    survivors = _entries(root)
    assert sorted(survivors) == [0, 1]  # the half-written entry 2 is not there under its name
    _assert_complete(survivors)
    assert len(_temps(root)) == 1  # its partial write stays a temporary file that no reader opens

    # the killed process held the build lock; the OS released it, so this build does not wait
    start = time.monotonic()
    SlowStore(root, log, delay=0.0).build(list(range(ENTRIES)))
    assert time.monotonic() - start < 10
    finished = _entries(root)
    assert sorted(finished) == list(range(ENTRIES))
    _assert_complete(finished)
    np.testing.assert_array_equal(finished[0], survivors[0])
    # entries 0 and 1 were not computed again; entry 2 twice (killed, then redone)
    assert sorted(computed(log)) == [0, 1, 2, 2, 3, 4, 5]


@pytest.mark.slow  # starts cache-builder processes
def test_sigint_during_a_cache_build_removes_its_partial_write(tmp_path: Path) -> None:
    root, log, builder = _killed_mid_build(tmp_path, signal.SIGINT)
    assert builder.returncode != 0
    survivors = _entries(root)
    assert sorted(survivors) == [0, 1]
    _assert_complete(survivors)
    assert _temps(root) == []  # Ctrl-C unwinds the write: not even a temporary file is left
    SlowStore(root, log, delay=0.0).build(list(range(ENTRIES)))
    assert sorted(_entries(root)) == list(range(ENTRIES))


@pytest.mark.slow  # starts cache-builder processes
def test_two_processes_building_one_cache_compute_each_entry_once(tmp_path: Path) -> None:
    root, log = tmp_path / "cache", tmp_path / "computed.log"
    first = _builder(root, log, ENTRIES, delay=0.2)
    _wait_for(lambda: len(computed(log)) >= 1)  # the first holds the lock and is building
    second = _builder(root, log, ENTRIES, delay=0.2)
    _, first_err = first.communicate(timeout=120)
    _, second_err = second.communicate(timeout=120)
    assert first.returncode == second.returncode == 0, first_err + second_err
    assert "another process is building" in second_err  # it waited instead of computing
    assert sorted(computed(log)) == list(range(ENTRIES))  # each entry once
    finished = _entries(root)
    assert sorted(finished) == list(range(ENTRIES))
    _assert_complete(finished)
    assert _temps(root) == []


def test_a_full_disk_is_named_and_keeps_the_entries_written_before(tmp_path: Path) -> None:
    root, log = tmp_path / "cache", tmp_path / "computed.log"

    class FillsTheDisk(SlowStore):
        def fill(self, job: int, out: np.ndarray) -> None:
            if job == 2:  # what writing to a memory map on a full device raises
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            super().fill(job, out)

    with pytest.raises(DatasetError) as err:
        FillsTheDisk(root, log, delay=0.0).build(list(range(ENTRIES)))
    message = str(err.value)
    assert "entry2-" in message and "no space left on the device" in message and str(root) in message
    assert "cache_dir" in message  # says what to do
    assert sorted(_entries(root)) == [0, 1]
    _assert_complete(_entries(root))
    assert _temps(root) == []
    SlowStore(root, log, delay=0.0).build(list(range(ENTRIES)))  # space freed: the rest is written
    assert sorted(_entries(root)) == list(range(ENTRIES))


def test_a_truncated_mat_file_is_named(tiny_copy: Path) -> None:
    mat = tiny_copy / "Data" / "2" / "Data.mat"
    mat.write_bytes(mat.read_bytes()[: mat.stat().st_size // 2])
    with pytest.raises(DatasetError, match=re.escape(f"{mat}: not a readable MATLAB 5 MAT file")):
        read_trial(tiny_copy, 2, ("p1_left", "p2_left"))


def test_a_view_missing_from_one_trial_is_named(tiny_copy: Path) -> None:
    video = tiny_copy / "Data" / "3" / "p2_left.mp4"
    video.unlink()
    with pytest.raises(DatasetError, match=re.escape(f"views ['p2_left'] have no video in '{video.parent}'")):
        read_trial(tiny_copy, 3, ("p1_left", "p2_left"))
    read_trial(tiny_copy, 3, ("p1_left",))  # the views it has still read


@pytest.mark.parametrize(
    ("key", "value"),
    [("--data.loader.batch_size", "many"), ("--trainer.max_epochs", "1.5"), ("--data.source.views", "p1_left")],
)
def test_a_config_value_of_the_wrong_type_is_named(
    key: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["fit", "--config", QUICKSTART, "--trainer.default_root_dir", str(tmp_path), key, value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert key.removeprefix("--") in err
    assert list(tmp_path.iterdir()) == []  # refused before anything was written
