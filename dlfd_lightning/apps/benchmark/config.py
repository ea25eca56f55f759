"""A benchmark config: its shared rules, its seeds and its rows, read and checked."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import yaml

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.datamodules.settings import flatten_settings, group_settings

TABLES: Final = ("feed-forward", "recurrent")
"""The paper's two tables, in order: a row belongs to one."""
PROTOCOL_KEYS: Final = (
    "root", "trials", "train_trials", "val_trials", "test_trials", "test_fraction", "val_fraction", "split_seed",
    "image_size", "grayscale", "sample_stride", "views", "sync",
)  # fmt: skip
"""Data settings every row shares (one split by trial, one image size, the same windows): a row may not change them.

Flat names (``split_seed`` for ``split.seed``, see :data:`~dlfd_lightning.datamodules.settings.FLAT_KEYS`)."""


@dataclasses.dataclass(frozen=True)
class BenchmarkRow:
    """One model of the benchmark.

    Attributes:
        name: The row's name in the tables (``F-CNN``, ``GRU``, ...).
        table: ``feed-forward`` or ``recurrent``: the paper's table it belongs to.
        model: The model section of a fit config (``class_path``, ``init_args``).
        data: Overrides of the shared data section for this row (e.g. a recurrent head's ``window``).
        trainer: Overrides of the shared trainer section (e.g. fewer epochs for VGG19).
        encoder: The row whose best checkpoint of the same seed is this row's frozen encoder (feature models).
        blank_images: Serve zero frames: the image ablation of the model.
    """

    name: str
    table: str
    model: Mapping[str, Any]
    data: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    trainer: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    encoder: str | None = None
    blank_images: bool = False

    @property
    def slug(self) -> str:
        """The row's name as a file name."""
        return "".join(c if c.isalnum() else "_" for c in self.name).strip("_").lower()


@dataclasses.dataclass(frozen=True)
class Benchmark:
    """A benchmark config: the shared rules, the seeds and the rows.

    Attributes:
        out: The output folder.
        seeds: Seeds every row runs with.
        data: The data section every row shares.
        trainer: The trainer section every row shares (the budget).
        rows: The rows, in table order; a row's encoder comes before it.
        plot_trial: The test trial of the trajectory plots (None: the first test trial).
    """

    out: str
    seeds: tuple[int, ...]
    data: Mapping[str, Any]
    trainer: Mapping[str, Any]
    rows: tuple[BenchmarkRow, ...]
    plot_trial: int | None = None


def _read_content(path: Path, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The config file's mapping, ``data`` and ``trainer`` as mappings, the overrides set.

    Raises:
        DatasetError: If the file cannot be read or is not a mapping.
    """
    try:
        content = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise DatasetError(f"benchmark config {path}: cannot read it ({err})") from err
    if not isinstance(content, dict):
        raise DatasetError(f"benchmark config {path}: not a mapping")
    content = dict(content)
    for section in ("data", "trainer"):
        content[section] = dict(content.get(section) or {})
    group_settings(content["data"], f"benchmark config {path}: data")  # a flat key of 0.x: named, with its group
    for key, value in overrides.items():
        section, dot, rest = key.partition(".")
        if dot and section in ("data", "trainer"):
            content[section][rest] = value
        else:
            content[key] = value
    return content


def _read_rows(path: Path, raws: Sequence[Any]) -> list[BenchmarkRow]:
    """The config's rows, each checked: a name and a model, known keys, the shared rules kept, its encoder before it.

    Raises:
        DatasetError: Naming the row and what is wrong with it.
    """
    rows: list[BenchmarkRow] = []
    row_keys = {f.name for f in dataclasses.fields(BenchmarkRow)}
    for i, raw in enumerate(raws):
        where = f"benchmark config {path}: row {i + 1}"
        if not isinstance(raw, dict) or "name" not in raw or "model" not in raw:
            raise DatasetError(f"{where}: needs a name and a model section")
        bad = sorted(set(raw) - row_keys)
        if bad:
            raise DatasetError(f"{where} ({raw['name']}): unknown key(s) {bad}; known: {sorted(row_keys)}")
        row = BenchmarkRow(**{"table": "feed-forward", **raw})
        group_settings(row.data, f"{where} ({row.name}): data")
        changed = sorted(set(flatten_settings(row.data)) & set(PROTOCOL_KEYS))
        if changed:
            raise DatasetError(f"{where} ({row.name}): {changed} are the benchmark's rules, shared by every row")
        if row.table not in TABLES:
            raise DatasetError(f"{where} ({row.name}): table must be one of {list(TABLES)}, got {row.table!r}")
        if row.encoder is not None and row.encoder not in [r.name for r in rows]:
            raise DatasetError(f"{where} ({row.name}): its encoder row {row.encoder!r} must come before it")
        rows.append(row)
    return rows


def _keep_only(path: Path, rows: list[BenchmarkRow], only: Sequence[str] | None) -> list[BenchmarkRow]:
    """The rows ``only`` names (all of them for None), with the encoder rows they need.

    Raises:
        DatasetError: For a name of no row, or an encoder row left out.
    """
    if only is None:
        return rows
    missing = sorted(set(only) - {r.name for r in rows})
    if missing:
        raise DatasetError(f"--only: no row(s) {missing} in {path}; it has {[r.name for r in rows]}")
    rows = [r for r in rows if r.name in only]
    needed = sorted({r.encoder for r in rows if r.encoder is not None} - set(only))
    if needed:
        raise DatasetError(f"--only: the rows' encoder row(s) {needed} must run too")
    return rows


def load_benchmark(path: str | Path, overrides: Mapping[str, Any] | None = None) -> Benchmark:
    """Read a benchmark config; ``overrides`` replace its keys (``out``, ``seeds``, ``data.root``, ``trainer.X``).

    The override ``only`` (a list of row names) keeps those rows alone.

    Raises:
        DatasetError: Naming the file and what is wrong with it (an unknown key, a row without a model, an
            encoder row that does not come first, ...).
    """
    path = Path(path)
    content = _read_content(path, overrides or {})
    content.pop("definitions", None)  # YAML anchors the rows share
    only = content.pop("only", None)  # run these rows alone (an override: --only '[F-CNN, GRU]')
    known = {f.name for f in dataclasses.fields(Benchmark)}
    unknown = sorted(set(content) - known)
    if unknown:
        raise DatasetError(f"benchmark config {path}: unknown key(s) {unknown}; known: {sorted(known)}")
    rows = _keep_only(path, _read_rows(path, content.get("rows") or []), only)
    if not rows:
        raise DatasetError(f"benchmark config {path}: no rows")
    names = [r.name for r in rows]
    if len(set(names)) != len(names):
        raise DatasetError(f"benchmark config {path}: row names must be distinct, got {names}")
    seeds = content.get("seeds") or [0]
    if not all(isinstance(s, int) for s in seeds):
        raise DatasetError(f"benchmark config {path}: seeds must be whole numbers, got {seeds}")
    return Benchmark(
        out=str(content.get("out") or f"outputs/benchmark/{path.stem}"),
        seeds=tuple(seeds),
        data=content["data"],
        trainer=dict(content.get("trainer") or {}),
        rows=tuple(rows),
        plot_trial=content.get("plot_trial"),
    )
