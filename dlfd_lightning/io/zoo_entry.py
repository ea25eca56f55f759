"""A zoo entry's ``entry.json``: the one file of facts beside its weights, read and checked without torch.

Every folder ``zoo/NAME/`` holds ``entry.json``; the registry (:mod:`~dlfd_lightning.io.zoo_registry`) is
built from these files, and each entry's card ``README.md`` is rendered from its file
(:mod:`~dlfd_lightning.io.zoo_cards`). The schema (every field required unless a default is given; no other
field is accepted, so a misspelt optional field is an error, not a silent default)::

    {
      "name": "gru_dlfd_p1",              # the folder's name, what load_pretrained takes
      "sha256": "89fa...",                # hex sha256 of weights.safetensors (64 characters)
      "task_class": "dlfd_lightning.tasks.sequence.RecurrentTask",
      "views": ["p1_left"],               # the camera views, in the model's order
      "window": 10, "image_size": [61, 78], "horizon": 25,
      "data": "d-lfd trials 1-40 (train), ...",   # the data and split, one line
      "figures": {"val/model/pos_mm": 0.01255, "val/model/pos_mm@25": 0.8075, ...},
                                          # by the names the tables log; the re-measure tests check val/*
      "online": "none (the model's poses as they are)",   # OnlineRule.describe() of the shipped rule
      "url": null,                        # default null: where to download the weights from
      "encoder": "fcnn_dlfd_p1",          # default null: the entry whose encoder wrote its features
      "card": {                           # the card's prose: README.md is rendered from it
        "summary": ["markdown under the title,", "a line a string"],   # or one string
        "rows": [["input", "..."], ["output", "..."], ["data", "..."], ["licence", "..."]],
                                          # the two-column table; its last row, the weights, is generated
        "weights_size": "0.8 MB",         # after the sha256 in that last row
        "figures_note": ["markdown above the figures table"],         # default "" (markdown, as summary)
        "table": {                        # default null: no figures table
          "stages": ["val", "test"], "steps": [1, 10, 25],
          "rows": [["this model", "model"], ["last command", "last_command"]],
                                          # label, predictor: the cells are figures <stage>/<predictor>/pos_mm@<step>
          "bold": "model",                # default "model": the predictor whose cells are bold (null: none)
          "figures": {"val/constant_velocity/pos_mm": 0.07035}   # default {}: cells beyond "figures"
        },
        "notes": ["markdown under the figures table"],                # default "" (markdown, as summary)
        "made_with": ["python -m dlfd_lightning fit ..."],           # the commands, in order ([]: no
                                          # "Made with" block); a command's continuation lines after a newline
        "use": ["from dlfd_lightning ..."]                           # default []: a usage block
      }
    }

A missing field, a field of the wrong type or an unknown field raises
:class:`~dlfd_lightning.core.errors.CheckpointError` naming the file and the field.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from dlfd_lightning.core.errors import CheckpointError
from dlfd_lightning.core.metric_names import step_key
from dlfd_lightning.io.zoo_fields import Fields

WEIGHTS_FILE: Final = "weights.safetensors"
"""The name of every entry's weights file in its folder."""


ENTRY_FILE: Final = "entry.json"
"""The name of every entry's facts file in its folder (this module's schema)."""


def pos_mm_key(stage: str, predictor: str, step: int) -> str:
    """The name the tables log for a predictor's mean position error: ``val/model/pos_mm@25`` (step 1: no ``@``)."""
    return f"{stage}/{predictor}/{step_key('pos_mm', step)}"


def table_cells(table: Table) -> list[list[str]]:
    """The figure name of every cell of ``table``, a list per row (stages outer, steps inner)."""
    return [[pos_mm_key(stage, predictor, step) for stage in table.stages for step in table.steps]
            for _, predictor in table.rows]  # fmt: skip


@dataclass(frozen=True)
class Weights:
    """One zoo entry: where its weights are, what they are for, and what they scored.

    Attributes:
        name: ``arch_dataset_views``, the name :func:`load_pretrained` takes; the entry's folder.
        sha256: hex digest of the weights file; loading refuses other bytes.
        task_class: the task that wrote them (``module.Class``).
        views: the camera views it reads, in its order.
        window: steps per window.
        image_size: (height, width) of its frames.
        horizon: future commands it predicts.
        data: the data and split it was trained on.
        figures: its mean position error (mm) and the baselines' on validation and test, by the names the
            tables log (``val/model/pos_mm``, ``test/last_command/pos_mm@25``, ...).
        url: where to download the file when the zoo folder lacks it (None: shipped only).
        encoder: for a model of cached features, the zoo entry whose image encoder wrote them (its frames go
            through that encoder first: ``--data.frames.encoder_ckpt zoo:<encoder>``, :meth:`Policy.from_pretrained`).
        online: the online rule its weights ship, as ``task.online_rule().describe()`` words it (None: not
            recorded; ``tests/io/test_zoo.py`` checks every shipped entry's against its weights).
    """

    name: str
    sha256: str
    task_class: str
    views: tuple[str, ...]
    window: int
    image_size: tuple[int, int]
    horizon: int
    data: str
    figures: Mapping[str, float] = field(default_factory=dict)
    url: str | None = None
    encoder: str | None = None
    online: str | None = None

    @property
    def file(self) -> str:
        """The weights' path inside the zoo folder (and the download cache): ``<name>/weights.safetensors``."""
        return f"{self.name}/{WEIGHTS_FILE}"


@dataclass(frozen=True)
class Table:
    """A card's table of mean position errors: a row per predictor, a column per stage and horizon step."""

    stages: tuple[str, ...]
    """``val``, ``test`` or both, in column order."""
    steps: tuple[int, ...]
    """The horizon steps, in column order within each stage."""
    rows: tuple[tuple[str, str], ...]
    """(label, predictor): the predictor names the figures of the row (``model``, ``last_command``, ...)."""
    bold: str | None = "model"
    """The predictor whose cells are bold (the entry's own), None for none."""
    figures: Mapping[str, float] = field(default_factory=dict)
    """The cells the entry's ``figures`` do not hold (other baselines, ablations, steps), by the same names."""


@dataclass(frozen=True)
class Card:
    """The prose of an entry's card ``README.md``; :func:`~dlfd_lightning.io.zoo_cards.render_card` lays it out."""

    summary: str
    rows: tuple[tuple[str, str], ...]
    weights_size: str
    made_with: tuple[str, ...]
    figures_note: str = ""
    table: Table | None = None
    notes: str = ""
    use: tuple[str, ...] = ()


@dataclass(frozen=True)
class Entry:
    """One ``entry.json``: the registry's record of the weights and the card's prose."""

    weights: Weights
    card: Card


def read_entry_file(path: str | Path) -> Entry:
    """The entry an ``entry.json`` holds, every field checked.

    Raises:
        CheckpointError: For a file that is missing or not JSON, or a missing, mistyped or unknown field,
            naming the file and the field.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{path}: cannot read the zoo entry ({err})") from err
    top = Fields(data, path, "")
    weights = Weights(
        name=top.text("name"),
        sha256=top.sha256("sha256"),
        task_class=top.text("task_class"),
        views=top.texts("views"),
        window=top.integer("window"),
        image_size=top.pair("image_size"),
        horizon=top.integer("horizon"),
        data=top.text("data"),
        figures=top.numbers("figures"),
        url=top.optional_text("url"),
        encoder=top.optional_text("encoder"),
        online=top.text("online"),
    )
    card = _read_card(top.section("card"))
    top.no_others()
    if card.table is not None:
        _check_table(path, card.table, weights.figures)
    if weights.name != path.parent.name:
        folder = path.parent.name
        raise CheckpointError(f"{path}: field 'name' is {weights.name!r}, but the entry's folder is {folder!r}")
    return Entry(weights, card)


def _check_table(path: Path, table: Table, figures: Mapping[str, float]) -> None:
    """Refuse a table cell no figure fills, and a table figure that is one of the entry's (two values, one shown)."""
    twice = sorted(set(table.figures) & set(figures))
    if twice:
        raise CheckpointError(f"{path}: field 'card.table.figures' repeats {twice[0]!r} of 'figures': keep it there")
    known = {**table.figures, **figures}
    missing = [key for row in table_cells(table) for key in row if key not in known]
    if missing:
        raise CheckpointError(f"{path}: field 'card.table.rows' needs the figure {missing[0]!r}, which neither "
                              "'figures' nor 'card.table.figures' holds")  # fmt: skip


def _read_card(fields: Fields) -> Card:
    table = fields.optional_section("table")
    card = Card(
        summary=fields.markdown("summary"),
        rows=fields.text_pairs("rows"),
        weights_size=fields.text("weights_size"),
        made_with=fields.texts("made_with"),
        figures_note=fields.markdown("figures_note", ""),
        table=None if table is None else _read_table(table),
        notes=fields.markdown("notes", ""),
        use=fields.texts("use", ()),
    )
    fields.no_others()
    return card


def _read_table(fields: Fields) -> Table:
    table = Table(
        stages=fields.texts("stages"),
        steps=tuple(fields.integers("steps")),
        rows=fields.text_pairs("rows"),
        bold=fields.optional_text("bold", "model"),
        figures=fields.numbers("figures", {}),
    )
    fields.no_others()
    return table


def entry_json(entry: Entry) -> dict[str, Any]:
    """The JSON object of an entry, in the schema's order (what :func:`read_entry_file` reads back)."""
    w, card = entry.weights, entry.card
    table = None
    if card.table is not None:
        t = card.table
        table = {"stages": list(t.stages), "steps": list(t.steps), "rows": [list(r) for r in t.rows],
                 "bold": t.bold, "figures": dict(t.figures)}  # fmt: skip
    return {
        "name": w.name, "sha256": w.sha256, "task_class": w.task_class, "views": list(w.views),
        "window": w.window, "image_size": list(w.image_size), "horizon": w.horizon, "data": w.data,
        "figures": dict(w.figures), "online": w.online, "url": w.url, "encoder": w.encoder,
        "card": {
            "summary": _lines(card.summary), "rows": [list(r) for r in card.rows], "weights_size": card.weights_size,
            "figures_note": _lines(card.figures_note), "table": table, "notes": _lines(card.notes),
            "made_with": list(card.made_with), "use": list(card.use),
        },
    }  # fmt: skip


def _lines(text: str) -> str | list[str]:
    """Markdown of several lines as the list of its lines (what :meth:`Fields.markdown` joins back)."""
    return text.split("\n") if "\n" in text else text


def write_entry_file(path: str | Path, data: Mapping[str, Any]) -> None:
    """Write an entry's JSON object (:func:`entry_json`, or one read and edited) as ``entry.json``."""
    from dlfd_lightning.core.files import atomic_write_text

    atomic_write_text(Path(path), json_text(data) + "\n")


def json_text(value: Any, indent: str = "") -> str:
    """JSON for people to read and edit.

    An object a field a line; a list of numbers or strings on one line when it is short or a pair (views, a
    table row), else an element a line.
    """
    inner = indent + "  "
    if isinstance(value, Mapping) and value:
        fields = [f"{inner}{json.dumps(str(k))}: {json_text(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(fields) + f"\n{indent}}}"
    if isinstance(value, list | tuple) and value:
        flat = json.dumps(list(value), ensure_ascii=False)
        if all(not isinstance(v, Mapping | list | tuple) for v in value) and (len(flat) <= 100 or len(value) <= 2):
            return flat
        return "[\n" + ",\n".join(inner + json_text(v, inner) for v in value) + f"\n{indent}]"
    return json.dumps(value, ensure_ascii=False)


def starting_entry(weights: Weights, size_bytes: int, command: str) -> dict[str, Any]:
    """The ``entry.json`` of a newly exported entry: its facts from the task, the prose and figures left to write."""
    card = Card(
        summary="TODO: what the model is, what it reads and predicts, how it was trained.",
        rows=(("input", "TODO"), ("output", "TODO"), ("data", "TODO"), ("licence", "TODO")),
        weights_size=f"{size_bytes / 1e6:.2g} MB",
        made_with=(command,),
    )
    return entry_json(Entry(weights, card))
