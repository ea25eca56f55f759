"""A real keyed-array store whose entries take a while, for the tests that kill or race its builders.

Run as a script it builds ``N`` entries into ``ROOT`` (``python slow_store.py ROOT LOG N DELAY [STALL]``), so a
test can start it as a separate process and send it SIGKILL or SIGINT, or start two at once. Every
computation of an entry appends the entry's label to ``LOG`` (one ``write`` of a short line in append mode is
atomic across processes), which is how a test counts what was computed, and by whom. Entry ``STALL``, once
half written, creates ``LOG.stalled`` and waits a minute: a signal sent after that file appears lands in the
middle of that entry's write, however loaded the machine.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from dlfd_lightning.data.store import ArrayStore

SHAPE = (64, 64)


class SlowStore(ArrayStore[int]):
    """Entry ``i`` is a (64, 64) float32 array of value ``i``; computing it takes ``delay`` seconds."""

    dtype = np.dtype(np.float32)
    what = "slow entry"

    def __init__(self, root: Path, log: Path, delay: float, stall_at: int | None = None) -> None:
        super().__init__(root, workers=0, progress=False)
        self.log = log
        self.delay = delay
        self.stall_at = stall_at

    def key_parts(self, job: int) -> dict[str, object]:
        return {"index": job}

    def label(self, job: int) -> str:
        return f"entry{job}"

    def shape(self, job: int) -> tuple[int, ...]:
        return SHAPE

    def fill(self, job: int, out: np.ndarray) -> None:
        fd = os.open(self.log, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
        try:
            os.write(fd, f"{os.getpid()} {job}\n".encode())
        finally:
            os.close(fd)
        out[: SHAPE[0] // 2] = job
        if job == self.stall_at:  # half written: where a kill hurts
            stalled(self.log).touch()
            time.sleep(60)
        time.sleep(self.delay)
        out[SHAPE[0] // 2 :] = job


def stalled(log: Path) -> Path:
    """The file that says the stalling entry is half written."""
    return log.with_name(log.name + ".stalled")


def computed(log: Path) -> list[int]:
    """The entries computed so far, one item per computation."""
    return [int(line.split()[1]) for line in log.read_text().splitlines()] if log.exists() else []


if __name__ == "__main__":
    # Ctrl-C as a terminal delivers it: a process started from a background job inherits SIGINT ignored, and
    # then Python installs no KeyboardInterrupt handler (the SIGINT test would wait for its timeout)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    root, log, count, delay = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
    stall = int(sys.argv[5]) if len(sys.argv) > 5 else None
    logging.basicConfig(level=logging.INFO, format="%(message)s")  # the store's "waiting" line, on stderr
    SlowStore(root, log, delay, stall).build(list(range(count)))
