"""Run folders and their tables, shared by the benchmark and transfer (and any sweep of runs to come).

A run folder is claimed by a marker file holding the settings its rows were measured with: a re-run with the
same settings resumes (every finished row, one JSON file in ``<out>/rows/``, is kept), a folder of other
settings is refused rather than mixed in. Tables are written atomically: a CSV, and Markdown tables of
``| cell | cell |`` lines under a ``|---|`` rule.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Collection, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.files import atomic_path

__all__ = ["claim", "markdown_table", "newest", "read_row", "write_csv", "write_row", "write_text"]


def claim(out: Path, marker: str, settings: Mapping[str, Any], what: str, grows: Collection[str] = ()) -> None:
    """Record ``settings`` in ``out / marker``, or check that the rows already there were measured with them.

    Args:
        out: The run folder (created if need be).
        marker: The file name of the settings in ``out``.
        settings: What the rows measure with, JSON-able (anything else is written as its ``str``).
        what: What the folder holds, for the refusal: ``a benchmark run``.
        grows: Settings a re-run may change, as it only adds rows (transfer's ``ks``: a new k adds its rows).

    Raises:
        DatasetError: If ``out`` holds rows of other settings, naming them.
    """
    plain = json.loads(json.dumps(settings, default=str))
    path = out / marker
    if path.is_file():
        earlier = json.loads(path.read_text())
        other = [key for key in plain if key not in grows and earlier.get(key) != plain[key]]
        if other:
            raise DatasetError(
                f"{out} holds {what} measured with other {', '.join(other)} (see {path}); give another --out or "
                "delete it"
            )
    out.mkdir(parents=True, exist_ok=True)
    write_text(path, json.dumps(plain, indent=1))


def read_row(out: Path, key: str) -> dict[str, Any] | None:
    """The finished row ``key`` of a run folder (``<out>/rows/<key>.json``), None if it has not finished."""
    path = out / "rows" / f"{key}.json"
    return dict(json.loads(path.read_text())) if path.is_file() else None


def write_row(out: Path, key: str, record: Mapping[str, Any]) -> None:
    """Keep a finished row: ``<out>/rows/<key>.json``, written atomically so a killed run leaves none half done."""
    (out / "rows").mkdir(parents=True, exist_ok=True)
    write_text(out / "rows" / f"{key}.json", json.dumps(record, indent=1))


def newest(folder: Path, name: str) -> Path | None:
    """The most recently modified file called ``name`` anywhere under ``folder``; None if there is none."""
    found = sorted(folder.rglob(name), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    """Write a CSV (a header line, then the rows) atomically."""
    with atomic_path(path) as tmp, tmp.open("w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(header)
        writer.writerows(rows)


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    """The lines of a Markdown table: the header, its rule and one line per row."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    return lines
