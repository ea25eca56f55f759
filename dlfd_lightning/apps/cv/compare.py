"""``cv --compare DIR ...``: finished cross-validations (variants of a recipe) side by side, from their ``cv.csv``."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

from dlfd_lightning.apps.cv.report import MODELS, _pct
from dlfd_lightning.apps.runs import markdown_table
from dlfd_lightning.core.errors import DatasetError


def compare(folders: Sequence[Path], steps: Sequence[int] = (1, 10, 25)) -> str:
    """A Markdown table of several cross-validations (variants of a recipe) side by side, from their ``cv.csv``.

    One line per folder and model predictor: the change against last_command at ``steps`` with the worst
    trial's in brackets: the figure a knob is chosen by.

    Raises:
        DatasetError: For a folder without a finished report.
    """
    header = ["cv", "predictor", *(f"step {s}: change (worst trial)" for s in steps)]
    rows = []
    for folder in folders:
        path = Path(folder) / "cv.csv"
        if not path.is_file():
            raise DatasetError(f"{path} is missing: run that cross-validation to the end first")
        with path.open(newline="") as file:
            pooled = [r for r in csv.DictReader(file) if r["trial"] == "all"]
        for name in MODELS:
            found = {int(r["step"]): r for r in pooled if r["predictor"] == name}
            if not found:
                continue
            cells = [
                f"{_pct(float(found[s]['change']))} ({_pct(float(found[s]['worst_change']))})" if s in found else ""
                for s in steps
            ]
            rows.append([Path(folder).name, name, *cells])
    return "\n".join(markdown_table(header, rows))
