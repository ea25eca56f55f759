"""Fixed-width text tables of the metrics: every predictor at each reported horizon step, and each trial."""

from __future__ import annotations

from dlfd_lightning.evaluation.metrics import METRIC_NAMES, split_step_key, step_key


def format_trial_table(
    by_trial: dict[int, dict[str, list[float]]], steps: list[int], reference: str, title: str = ""
) -> str:
    """Render each trial's mean position error (mm): the model, ``reference`` and the change, at ``steps``."""
    header = f"{'trial':<8}" + "".join(f"{f'step {s}: model / {reference}':>34}" for s in steps)
    lines = [f"{title} one by one: mean position error (mm) of the model and {reference}, and the change", header]
    for trial in sorted(by_trial):
        cells = []
        for s in steps:
            model, base = by_trial[trial]["model"][s - 1], by_trial[trial][reference][s - 1]
            cells.append(f"{f'{model:.4g} / {base:.4g} ({100 * (model / base - 1):+.0f}%)':>34}")
        lines.append(f"{trial:<8}" + "".join(cells))
    return "\n".join(lines)


def format_table(table: dict[str, dict[str, float]], title: str = "") -> str:
    """Render {predictor: {metric: value}} as fixed-width text tables, one per horizon step.

    Keys are metric names at step 1 and ``name@h`` at step h (see :func:`~dlfd_lightning.evaluation.metrics.step_key`).
    The columns are :data:`METRIC_NAMES`, then any further metric a row has (see
    :meth:`~dlfd_lightning.tasks.base.PoseTask.extra_metrics`); a row without one shows ``-`` there.
    """
    keys = [split_step_key(k) for values in table.values() for k in values]  # (metric, step)
    steps = sorted({step for _, step in keys})
    blocks = []
    for step in steps:
        extra = list(dict.fromkeys(m for m, s in keys if s == step and m not in METRIC_NAMES))
        columns = {m: max(10, len(m) + 2) for m in [*METRIC_NAMES, *extra]}  # name -> width, in order
        header = f"{'predictor':<18}" + "".join(f"{m:>{w}}" for m, w in columns.items())
        ahead = "" if len(steps) == 1 else f", horizon step {step}"
        lines = [f"{title}{ahead}: paper metrics in label z-units over 7 outputs; pos in mm, rot in degrees", header]
        for name, values in table.items():
            at_step = {m: step_key(m, step) for m in columns}
            cells = (
                f"{values[at_step[m]]:>{w}.4g}" if at_step[m] in values else f"{'-':>{w}}" for m, w in columns.items()
            )
            lines.append(f"{name:<18}" + "".join(cells))
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)
