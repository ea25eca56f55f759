"""Run folders, their fits and their tables, shared by the benchmark, transfer and cross-validation.

A run folder is claimed by a marker file holding the settings its rows were measured with: a re-run with the
same settings resumes (every finished row, one JSON file in ``<out>/rows/``, is kept), a folder of other
settings is refused rather than mixed in. :func:`fit_run` is one row's ``fit`` (the command line's, resumed
from its newest epoch when it was killed) and what the rows keep of it. Tables are written atomically: a
CSV, and Markdown tables of ``| cell | cell |`` lines under a ``|---|`` rule.
"""

from __future__ import annotations

import csv
import json
import logging
import time
from collections.abc import Collection, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.files import atomic_path
from dlfd_lightning.training.cli import build_cli

__all__ = [
    "claim", "fit_run", "markdown_table", "newest", "read_row", "scored_checkpoint", "write_csv", "write_row",
    "write_text",
]  # fmt: skip

log = logging.getLogger(__name__)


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


def scored_checkpoint(checkpoint: str) -> str:
    """The checkpoint the tables scored: the calibrated copy ``test_after_fit`` writes for a model with a band."""
    if not checkpoint:
        return checkpoint
    calibrated = Path(checkpoint).with_name(f"{Path(checkpoint).stem}-calibrated.ckpt")
    return str(calibrated) if calibrated.is_file() else checkpoint


def fit_run(config: Mapping[str, Any], folder: Path, what: str) -> dict[str, Any]:
    """Fit and test one run of a fit ``config`` in ``folder`` (resuming a killed one); what its row keeps.

    The config is written to ``folder/config.yaml`` and run by the command line's ``fit`` (its
    ``test_after_fit`` tables). A killed single model resumes from its newest ``last.ckpt``; an ensemble
    resumes member by member on its own.

    Returns:
        ``checkpoint`` (the scored one: calibrated where the model has a band), ``log_dir``, ``fit_s`` (wall),
        ``infer_ms`` (test time per window, from a Timer callback if the config has one), ``params``, ``val``
        and ``test`` (the stages' tables), ``test_by_step`` (every step's metrics, None for H = 1).
    """
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "config.yaml"
    write_text(path, yaml.safe_dump(json.loads(json.dumps(config, default=str)), sort_keys=False))
    args = ["fit", "--config", str(path)]
    last = newest(folder, "last.ckpt")
    is_ensemble = str(config.get("model", {}).get("class_path", "")).endswith(".EnsembleTask")
    if last is not None and not is_ensemble:  # killed mid-row: go on from its newest epoch
        log.info("%s resumes from %s", what, last)
        args += ["--ckpt_path", str(last)]
    tic = time.perf_counter()
    cli = build_cli(args)
    wall = time.perf_counter() - tic
    log_dir = Path(cli.trainer.log_dir or folder)
    callback = cli.trainer.checkpoint_callback
    best = scored_checkpoint(cli._fitted_checkpoint or (getattr(callback, "best_model_path", "") if callback else ""))
    tables = {stage: json.loads((log_dir / f"{stage}_metrics.json").read_text()) for stage in ("val", "test")}
    by_step = log_dir / "test_metrics_by_step.json"
    test_windows = len(cli.datamodule.datasets["test"])
    test_s = _test_seconds(cli.trainer)
    return {
        "checkpoint": str(best),
        "log_dir": str(log_dir),
        "fit_s": wall,
        "infer_ms": 1000.0 * test_s / max(test_windows, 1) if test_s else float("nan"),
        "params": sum(p.numel() for p in cli.model.parameters()),
        "val": tables["val"],
        "test": tables["test"],
        "test_by_step": json.loads(by_step.read_text()) if by_step.is_file() else None,
    }


def _test_seconds(trainer: Any) -> float:
    """Seconds of the trainer's last test run (its Timer callback), 0 without one."""
    from lightning.pytorch.callbacks import Timer

    for callback in trainer.callbacks:
        if isinstance(callback, Timer):
            return float(callback.time_elapsed("test"))
    return 0.0
