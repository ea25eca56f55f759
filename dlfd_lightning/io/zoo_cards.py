"""Every zoo entry's card ``README.md``, rendered from its ``entry.json`` (torch-free).

The card is generated, never edited by hand: its facts (sha256, figures) are the registry's, its prose the
``card`` fields of the entry (:mod:`~dlfd_lightning.io.zoo_entry` has the schema). After editing an
``entry.json``::

    python -m dlfd_lightning zoo card          # rewrite every zoo/NAME/README.md (zoo card NAME: one)

``tests/io/test_zoo.py`` fails when a card differs from what its entry renders.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Final

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.io.zoo_entry import ENTRY_FILE, WEIGHTS_FILE, Entry, Table, table_cells

CARD_FILE: Final = "README.md"
"""The name of every entry's card in its folder."""


GENERATED: Final = "<!-- generated from entry.json: edit that file, then run `python -m dlfd_lightning zoo card` -->"
"""The card's first line: a reader about to edit it is sent to its source."""


STAGE_NAMES: Final = {"val": "validation", "test": "test"}
"""How a table's column names a stage when it has one step only."""


def figure_format(value: float) -> str:
    """A figure as the cards print it: four significant digits, trailing zeros kept (0.0907 -> ``0.09070``)."""
    return f"{value:#.4g}"


def _column(stage: str, step: int, table: Table) -> str:
    if len(table.steps) == 1:
        return STAGE_NAMES.get(stage, stage)
    return f"step {step}" if len(table.stages) == 1 else f"{stage} step {step}"


def render_table(table: Table, figures: Mapping[str, float], source: str) -> str:
    """The markdown of a figures table: a row per predictor, its cells from ``figures`` or the table's own.

    Raises:
        CheckpointError: For a cell whose figure neither holds, naming ``source`` and the figure.
    """
    known = {**table.figures, **figures}
    header = ["predictor", *(_column(stage, step, table) for stage in table.stages for step in table.steps)]
    lines = [_row(header), "|" + "---|" * len(header)]
    for (label, predictor), keys in zip(table.rows, table_cells(table), strict=True):
        missing = [key for key in keys if key not in known]
        if missing:
            raise CheckpointError(f"{source}: the card's table needs the figure {missing[0]!r}, which neither "
                                  "'figures' nor 'card.table.figures' holds")  # fmt: skip
        cells = [figure_format(known[key]) for key in keys]
        if predictor == table.bold:
            cells = [f"**{cell}**" for cell in cells]
        lines.append(_row([label, *cells]))
    return "\n".join(lines)


def _row(cells: Iterable[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _code(lines: Sequence[str]) -> str:
    """Commands as an indented code block; a command's continuation lines keep their own indent beyond it."""
    return "\n".join("    " + line for command in lines for line in command.split("\n"))


def render_card(entry: Entry, source: str = ENTRY_FILE) -> str:
    """The card ``README.md`` of an entry: title, summary, facts table, figures, notes, commands.

    Raises:
        CheckpointError: For a table cell with no figure (see :func:`render_table`).
    """
    w, card = entry.weights, entry.card
    weights_row = ("weights", f"`{WEIGHTS_FILE}`, sha256 `{w.sha256}`, {card.weights_size}")
    facts = "\n".join(["| | |", "|---|---|", *(_row(row) for row in (*card.rows, weights_row))])
    blocks = [f"{GENERATED}\n# {w.name}", card.summary, facts, card.figures_note]
    if card.table is not None:
        blocks.append(render_table(card.table, w.figures, source))
    blocks.append(card.notes)
    if card.made_with:
        blocks += ["Made with:", _code(card.made_with)]
    if card.use:
        blocks += ["Use:", _code(card.use)]
    return "\n\n".join(block for block in blocks if block) + "\n"


def card_path(folder: Path, name: str) -> Path:
    """Where entry ``name``'s card is in the zoo folder ``folder``."""
    return folder / name / CARD_FILE


def write_cards(folder: Path, entries: Mapping[str, Entry]) -> list[Path]:
    """Render and write the card of every entry of ``entries`` into ``folder``; the cards that changed."""
    changed = []
    for name, entry in sorted(entries.items()):
        path = card_path(folder, name)
        text = render_card(entry, str(path.with_name(ENTRY_FILE)))
        if not path.is_file() or path.read_text() != text:
            path.write_text(text)
            changed.append(path)
    return changed
