"""The transfer's rows and outputs: the table, the CSV and the plot."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path

from dlfd_lightning.apps.runs import markdown_table, write_csv, write_text
from dlfd_lightning.evaluation.metrics import reported_steps, step_key

log = logging.getLogger("dlfd_lightning.apps.transfer.run")  # the transfer's one logger


@dataclasses.dataclass
class TransferRow:
    """One line of the transfer table: how a model was obtained and what it scored.

    Attributes:
        name: ``zero-shot``, ``fine-tune <mode>``, ``scratch`` or a baseline's name.
        k: training trials of the new views it saw (0: none).
        trials: those trials.
        figures: ``{stage}/{predictor}/{metric}`` as the tasks log them, for ``val`` and ``test``.
        trainable: weights it trained (0: none).
        seconds: wall time of its training and evaluation.
    """

    name: str
    k: int = 0
    trials: list[int] = dataclasses.field(default_factory=list)
    figures: dict[str, float] = dataclasses.field(default_factory=dict)
    trainable: int = 0
    seconds: float = 0.0

    @property
    def key(self) -> str:
        """The row's file name in ``<out>/rows``."""
        return f"{self.name.replace(' ', '_').replace(',', '')}-k{self.k}"


def table_columns(horizon: int) -> list[tuple[str, str]]:
    """(header, figure key) of the table's error columns: mean position error at each reported step, val and test."""
    return [
        (f"{stage} mm @{s}", f"{stage}/model/{step_key('pos_mm', s)}")
        for stage in ("val", "test")
        for s in reported_steps(horizon)
    ]


def format_transfer_table(rows: Sequence[TransferRow], horizon: int) -> str:
    """The rows as a Markdown table: how each model was obtained, then its mean position error (mm) by step."""
    columns = table_columns(horizon)
    header = ["model", "k trials", "trained weights", *(c for c, _ in columns), "time s"]
    lines = []
    for row in rows:
        cells = [row.name, str(row.k), f"{row.trainable:,}"]
        cells += [f"{row.figures[key]:.4g}" if key in row.figures else "-" for _, key in columns]
        cells.append(f"{row.seconds:.1f}" if row.seconds else "-")
        lines.append(cells)
    return "\n".join(markdown_table(header, lines))


def write_outputs(rows: Sequence[TransferRow], out: Path, horizon: int) -> None:
    """``transfer.md`` (the table), ``transfer.csv`` (every figure) and ``transfer.png`` (error against k)."""
    from dlfd_lightning.evaluation.plots import plot_transfer

    table = format_transfer_table(rows, horizon)
    write_text(out / "transfer.md", table + "\n")
    keys = sorted({key for row in rows for key in row.figures})
    lines = (
        [row.name, row.k, " ".join(map(str, row.trials)), row.trainable, f"{row.seconds:.1f}",
         *(row.figures.get(k, "") for k in keys)]
        for row in rows
    )  # fmt: skip
    write_csv(out / "transfer.csv", ["model", "k", "trials", "trainable", "seconds", *keys], lines)
    steps = sorted({1, horizon})
    plot_transfer([(row.name, row.k, row.figures) for row in rows], out / "transfer.png", steps, title=out.name)
    log.info("transfer table (mean position error, mm):\n%s\nwrote %s", table, out)
