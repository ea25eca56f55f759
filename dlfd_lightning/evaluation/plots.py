"""Figures a researcher looks at instead of reading tables (matplotlib, written as PNG without a display)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dlfd_lightning.core.errors import DatasetError
from dlfd_lightning.core.files import atomic_path

# the learned model drawn boldly, each baseline in its own dashed style
LINE_STYLES: dict[str, dict[str, Any]] = {
    "model": {"color": "tab:blue", "linewidth": 2.2},
    "last_command": {"color": "tab:red", "linestyle": "--"},
    "constant_velocity": {"color": "tab:green", "linestyle": "-."},
    "persistence": {"color": "tab:gray", "linestyle": ":"},
}

# the models of further runs in plot_runs_by_horizon, dotted, in colours no baseline uses
_FURTHER_RUNS = ("tab:orange", "tab:purple", "tab:brown", "tab:olive")


def plot_error_by_horizon(
    curves: Mapping[str, Sequence[float]],
    path: str | Path,
    title: str = "",
    ylabel: str = "mean position error (mm)",
    styles: Mapping[str, Mapping[str, Any]] | None = None,
    log_scale: bool = True,
) -> Path:
    """Error against horizon step for each predictor, one line each, log-scaled error axis by default.

    Args:
        curves: predictor name -> its error at horizon steps 1 .. H.
        path: the PNG to write (atomically: an interrupted write leaves no broken file).
        title: the figure's title.
        ylabel: what the curves measure.
        styles: matplotlib line options by curve name, over the defaults (the model bold, each baseline
            dashed in its own way; other names take the next colour).
        log_scale: a log-scaled error axis (False: linear, e.g. for errors relative to a baseline).

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")  # no display on a training server
    from matplotlib import pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    chosen = {**LINE_STYLES, **(styles or {})}
    for name, values in curves.items():
        steps = range(1, len(values) + 1)
        ax.plot(steps, values, label=name, marker="o" if len(values) <= 12 else None, **chosen.get(name, {}))
    if log_scale:
        ax.set_yscale("log")
    ax.set_xlabel("horizon step (samples ahead of t)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8 if len(curves) > 6 else None)
    fig.tight_layout()
    return _save(fig, path)


def plot_runs_by_horizon(runs: Mapping[str, str | Path], path: str | Path, title: str = "") -> Path:
    """One PNG of several runs' position error against horizon.

    The first run's model and baselines, then the model of each further run under its name (e.g. the image
    ablation of the first).

    Args:
        runs: name -> a ``<stage>_metrics_by_step.json`` that a run with ``--data.windows.horizon`` > 1 wrote.
        path: the PNG to write.
        title: the figure's title.

    Returns:
        The path written.

    Raises:
        DatasetError: If a file is missing or is not such a table.
    """
    curves: dict[str, Sequence[float]] = {}
    styles: dict[str, Mapping[str, Any]] = {}
    for i, (name, file) in enumerate(runs.items()):
        try:
            table = json.loads(Path(file).read_text())
            model = table["model"]["pos_mm"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise DatasetError(
                f"{file}: not a <stage>_metrics_by_step.json of a run with --data.windows.horizon > 1 ({err})"
            ) from err
        curves[name] = model
        if i == 0:
            styles[name] = LINE_STYLES["model"]
            curves.update({p: v["pos_mm"] for p, v in table.items() if p != "model"})
        else:  # thinner and dotted over the first run's model, which it may hide where they agree
            colour = _FURTHER_RUNS[(i - 1) % len(_FURTHER_RUNS)]
            styles[name] = {"color": colour, "linewidth": 1.6, "linestyle": (0, (1, 1.5))}
    return plot_error_by_horizon(curves, path, title=title, styles=styles)


def plot_error_by_size(
    by_size: Mapping[str, Mapping[str, float]],
    path: str | Path,
    title: str = "",
    baselines: Mapping[str, Mapping[str, float]] | None = None,
) -> Path:
    """Mean position error against ensemble size (the first k members): one panel per reported horizon step.

    Args:
        by_size: ``{k: {metric: value}}`` with metric keys ``pos_mm`` and ``pos_mm@h`` (see
            :func:`~dlfd_lightning.evaluation.metrics.step_key`), as an ensemble's test writes them.
        path: the PNG to write (atomically).
        title: the figure's title.
        baselines: ``{name: {metric: value}}`` drawn as horizontal lines (the same keys), e.g. ``last_command``.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    sizes = [int(k) for k in by_size]
    keys = [key for key in next(iter(by_size.values())) if key.split("@")[0] == "pos_mm"]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys) + 1.0, 3.8), dpi=120, squeeze=False)
    for ax, key in zip(axes[0], keys, strict=True):
        style = {"marker": "o", **LINE_STYLES["model"]}
        ax.plot(sizes, [by_size[str(k)][key] for k in sizes], label="ensemble", **style)
        for name, values in (baselines or {}).items():
            if key in values:
                ax.axhline(values[key], label=name, **LINE_STYLES.get(name, {"color": "black", "linestyle": "--"}))
        ax.set_title(f"horizon step {key.partition('@')[2] or '1'}")
        ax.set_xlabel("ensemble size (first k members)")
        ax.set_xticks(sizes)
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("mean position error (mm)")
    axes[0][-1].legend()
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_error_by_trial(
    by_trial: Mapping[int, Mapping[str, Sequence[float]]],
    steps: Sequence[int],
    reference: str,
    path: str | Path,
    title: str = "",
) -> Path:
    """The model's position error on each trial relative to a baseline, one bar per trial and horizon step.

    Args:
        by_trial: trial -> predictor -> mean error at steps 1 .. H (as ``TrialErrors.compute`` gives it).
        steps: the 1-based horizon steps to draw, one bar of each trial per step.
        reference: the baseline the bars compare with (the one the model corrects).
        path: the PNG to write.
        title: the figure's title.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    trials = sorted(by_trial)
    width = 0.8 / len(steps)
    fig, ax = plt.subplots(figsize=(max(6.4, 0.5 * len(trials) * len(steps)), 4.2), dpi=120)
    for i, step in enumerate(steps):
        change = [100 * (by_trial[t]["model"][step - 1] / by_trial[t][reference][step - 1] - 1) for t in trials]
        offsets = [k + (i - (len(steps) - 1) / 2) * width for k in range(len(trials))]
        ax.bar(offsets, change, width=width, label=f"step {step}")
    ax.axhline(0.0, color="black", linewidth=0.8)
    ax.set_xticks(range(len(trials)), [str(t) for t in trials])
    ax.set_xlabel("trial")
    ax.set_ylabel(f"model vs {reference} (% of its error)")
    ax.set_title(title)
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig: Any, path: str | Path) -> Path:
    """Write ``fig`` as a PNG atomically (an interrupted write leaves no broken file) and close it."""
    from matplotlib import pyplot as plt

    target = Path(path)
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return target


def plot_transfer(
    rows: Sequence[tuple[str, int, Mapping[str, float]]], path: str | Path, steps: Sequence[int] = (1,), title: str = ""
) -> Path:
    """Test error against the number of the new views' training trials: one panel per horizon step.

    Args:
        rows: ``(name, k, figures)`` of each transfer row (figures keyed ``test/model/pos_mm@h``); rows with
            k > 0 are drawn as lines over k (one per name), rows with k = 0 (zero-shot, the baselines) as
            horizontal lines.
        path: the PNG to write (atomically).
        steps: the horizon steps to draw.
        title: the figure's title.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, axes = plt.subplots(1, len(steps), figsize=(4.6 * len(steps) + 1.0, 4.0), dpi=120, squeeze=False)
    trained = sorted({name for name, k, _ in rows if k > 0})
    colours = dict(zip(trained, ("tab:orange", "tab:purple", "tab:brown", "tab:olive", "tab:cyan"), strict=False))
    for ax, step in zip(axes[0], steps, strict=True):
        key = "test/model/pos_mm" if step == 1 else f"test/model/pos_mm@{step}"
        for name in trained:
            points = sorted((k, f[key]) for n, k, f in rows if n == name and k > 0 and key in f)
            ax.plot(*zip(*points, strict=True), marker="o", label=name, color=colours.get(name))
        flat = {name: figures[key] for name, k, figures in rows if k == 0 and key in figures}
        # the axis spans the learned rows and the best baseline; a baseline far above is named, not drawn
        shown = [f[key] for _, k, f in rows if k > 0 and key in f]
        shown += [v for n, v in flat.items() if n not in LINE_STYLES]
        best_baseline = min((v for n, v in flat.items() if n in LINE_STYLES), default=max(shown, default=1.0))
        top = 1.04 * max([*shown, best_baseline])
        for name, value in flat.items():
            style = LINE_STYLES.get(name, {"color": "tab:blue", "linewidth": 1.6})
            if "neutral" in name:
                style = {"color": "tab:blue", "linestyle": (0, (1, 1))}
            if value > top:
                ax.plot([], [], label=f"{name} ({value:.3g}, above)", **style)
            else:
                ax.axhline(value, label=name, **style)
        ks = sorted({k for _, k, _ in rows if k > 0})
        ax.set_xscale("log")
        ax.set_xticks(ks, [str(k) for k in ks])
        ax.minorticks_off()
        ax.set_ylim(0.98 * min([*shown, best_baseline]), top)
        ax.set_xlabel("training trials of the new views (k)")
        ax.set_title(f"horizon step {step}")
        ax.grid(True, alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))  # the last panel names all
    axes[0][0].set_ylabel("test mean position error (mm)")
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def _next_command_predictions(predictions: str | Path, trial_number: int) -> tuple[Any, Any, Any]:
    """A ``predictions.csv``'s step-1 rows of one trial: (S,) samples t, (S, 3) positions mm, (S, 3) std or None.

    Raises:
        DatasetError: If the file holds no row of the trial.
    """
    import csv

    import numpy as np

    with Path(predictions).open() as file:
        rows = [r for r in csv.DictReader(file) if int(r["trial"]) == trial_number and int(r["step"]) == 1]
    if not rows:
        raise DatasetError(f"{predictions} holds no prediction of trial {trial_number}")
    t = np.array([int(r["t"]) for r in rows])  # (S,) samples whose next command was predicted
    pred = np.array([[float(r[a]) for a in ("x", "y", "z")] for r in rows])  # (S, 3) mm
    std = np.array([[float(r[f"std_{a}"]) for a in ("x", "y", "z")] for r in rows]) if "std_x" in rows[0] else None
    return t, pred, std


def plot_trajectory(predictions: str | Path, trial: Any, trial_number: int, path: str | Path, title: str = "") -> Path:
    """Arm 2's commanded position on one trial, true against predicted (next command), with the band; and the error.

    Args:
        predictions: a ``predictions.csv`` of :class:`~dlfd_lightning.training.callbacks.PredictionWriter` (rows of
            trial, t, step, pose and, for a model with a band, its std).
        trial: the :class:`~dlfd_lightning.data.dlfd.reader.Trial` of ``trial_number`` (its commands f are the truth).
        trial_number: the trial to draw.
        path: the PNG to write (atomically).
        title: the figure's title (the model's name).

    Returns:
        The path written.

    Raises:
        DatasetError: If the predictions hold no row of the trial.
    """
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    t, pred, std = _next_command_predictions(predictions, trial_number)
    truth = trial.arm2_next[:, 4:7]  # (N, 3) the commands f, mm
    measured = trial.arm2_pose[:, 4:7]  # (N, 3) d
    # the last-command rule at t: the command sent at t-1 plus the last measured step
    last = np.where(t[:, None] > 0, truth[np.maximum(t - 1, 0)] + measured[t] - measured[np.maximum(t - 1, 0)],
                    measured[t])  # fmt: skip
    fig, axes = plt.subplots(4, 1, figsize=(7.0, 8.4), dpi=120, sharex=True)
    for i, (ax, axis) in enumerate(zip(axes[:3], ("x", "y", "z"), strict=True)):
        ax.plot(np.arange(len(truth)), truth[:, i], color="black", linewidth=1.2, label="commanded (truth)")
        ax.plot(t, pred[:, i], **LINE_STYLES["model"], label="model")
        if std is not None:
            ax.fill_between(t, pred[:, i] - 1.96 * std[:, i], pred[:, i] + 1.96 * std[:, i], color="tab:blue",
                            alpha=0.25, label="95% band")  # fmt: skip
        ax.set_ylabel(f"{axis} (mm)")
        ax.ticklabel_format(axis="y", useOffset=False)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[3].plot(t, np.linalg.norm(pred - truth[t], axis=1), **LINE_STYLES["model"], label="model")
    axes[3].plot(t, np.linalg.norm(last - truth[t], axis=1), **LINE_STYLES["last_command"], label="last_command")
    if std is not None:  # at the scale of the trajectory the band is a hair: here, beside the error it bounds
        radius = 1.96 * np.linalg.norm(std, axis=1)  # (S,) mm
        axes[3].plot(t, radius, color="tab:blue", linestyle=":", label="95% band, radius")
    axes[3].set_yscale("log")
    axes[3].set_ylabel("position error (mm)")
    axes[3].set_xlabel("sample t (40 ms)")
    axes[3].grid(True, which="both", alpha=0.3)
    axes[3].legend(fontsize=8)
    fig.suptitle(f"{title}: Arm 2 on test trial {trial_number}, next command")
    fig.tight_layout()
    return _save(fig, path)
