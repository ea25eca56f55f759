"""How a metric at a horizon step is named in tables, logs and the zoo's ``entry.json`` files (torch-free).

:mod:`~dlfd_lightning.evaluation.metrics` computes the metrics and re-exports these; the zoo's registry, which
must import no torch, reads its figures by the same names.
"""

from __future__ import annotations


def step_key(metric: str, step: int) -> str:
    """The name of ``metric`` at horizon ``step`` in tables and logs: ``pos_mm`` at step 1, ``pos_mm@5`` at 5."""
    return metric if step == 1 else f"{metric}@{step}"


def split_step_key(key: str) -> tuple[str, int]:
    """The inverse of :func:`step_key`: ``pos_mm@5`` -> (``pos_mm``, 5), ``MAE`` -> (``MAE``, 1)."""
    metric, _, step = key.partition("@")
    return metric, int(step) if step else 1
