"""The figures of a cross-validation: each trial's change against the baseline, the error with its interval."""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from dlfd_lightning.core.files import atomic_path
from dlfd_lightning.evaluation.plots import LINE_STYLES


def plot_change_by_trial(
    trials: Sequence[int], changes: np.ndarray, steps: Sequence[int], path: Path, title: str, limit: float = 5.0
) -> Path:
    """Each trial's change (%) of the model's mean position error against the baseline, bars per step.

    Args:
        trials: (T,) the trials, in the bars' order.
        changes: (T, S) the change in % at each of ``steps`` (negative: the model is better).
        steps: The S horizon steps shown.
        path: The PNG to write (atomically).
        title: The figure's title.
        limit: A dashed line at this many % worse: the worst a trial may be.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, ax = plt.subplots(figsize=(min(16.0, max(6.4, 0.07 * len(trials) * len(steps))), 4.2), dpi=120)
    width = 0.8 / len(steps)
    x = np.arange(len(trials))
    for i, step in enumerate(steps):
        ax.bar(x + (i - (len(steps) - 1) / 2) * width, changes[:, i], width, label=f"step {step}")
    ax.axhline(0.0, color="black", linewidth=0.8)
    ax.axhline(limit, color="tab:red", linestyle="--", linewidth=0.9, label=f"{limit:+.0f}%")
    ax.set_xticks(x, [str(t) for t in trials], fontsize=7, rotation=90 if len(trials) > 20 else 0)
    ax.set_xlabel("trial (scored by the fold that held it out)")
    ax.set_ylabel("change of mean position error vs last_command (%)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def plot_error_with_interval(
    curves: Mapping[str, np.ndarray],
    intervals: Mapping[str, tuple[np.ndarray, np.ndarray]],
    changes: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    path: Path,
    title: str,
) -> Path:
    """Left: mean position error against horizon step, the models' bootstrap interval shaded; right: the change.

    Args:
        curves: predictor -> (H,) its pooled mean error (mm).
        intervals: predictor -> its interval's (H,) lower and upper ends (mm).
        changes: model -> (H,) its change against the baseline (%) and the (H,) ends of its paired interval.
        path: The PNG to write (atomically).
        title: The figure's title.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, (ax, right) = plt.subplots(1, 2, figsize=(11.5, 4.2), dpi=120)
    extra = itertools.cycle(("tab:orange", "tab:purple", "tab:brown", "tab:olive", "tab:pink", "tab:cyan", "navy"))
    colours: dict[str, object] = {}
    for name, values in curves.items():
        style = dict(LINE_STYLES.get(name) or {"color": next(extra)})
        colours[name] = style.get("color")
        steps = np.arange(1, len(values) + 1)
        ax.plot(steps, values, label=name, **style)
        if name in intervals:
            low, high = intervals[name]
            ax.fill_between(steps, low, high, color=style.get("color"), alpha=0.2, linewidth=0)
    ax.set_yscale("log")
    ax.set_xlabel("horizon step (samples ahead of t)")
    ax.set_ylabel("mean position error, out of fold (mm)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    for name, (values, low, high) in changes.items():
        steps = np.arange(1, len(values) + 1)
        right.plot(steps, values, label=name, color=colours.get(name), linewidth=2.0)
        right.fill_between(steps, low, high, color=colours.get(name), alpha=0.2, linewidth=0)
    right.axhline(0.0, color="tab:red", linestyle="--", linewidth=1.0, label="last_command")
    right.set_xlabel("horizon step (samples ahead of t)")
    right.set_ylabel("change vs last_command (%)")
    right.legend(fontsize=8, title="shaded: 95% over trials", title_fontsize=8)
    right.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


def plot_drift(
    trials: Sequence[int],
    changes: Mapping[str, np.ndarray],
    blocks: Mapping[str, np.ndarray],
    block_trials: Sequence[Sequence[int]],
    steps: Sequence[int],
    path: Path,
    title: str,
    limit: float = 5.0,
) -> Path:
    """The change against the baseline by trial index, one panel per step: each trial's, and each block's pooled.

    Args:
        trials: (T,) the scored trials, ascending (the order of recording).
        changes: predictor -> (T, S) each trial's change in % at each of ``steps``.
        blocks: predictor -> (B, S) each block's pooled change in %.
        block_trials: The B blocks' trials (drawn as spans, their edges dashed).
        steps: The S horizon steps.
        path: The PNG to write (atomically).
        title: The figure's title.
        limit: A dotted line at this many % worse: the worst a trial may be.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, axes = plt.subplots(1, len(steps), figsize=(4.2 * len(steps), 3.8), dpi=120, sharex=True, squeeze=False)
    colours = dict(zip(changes, itertools.cycle(("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:grey"))))
    x = np.asarray(trials)
    for i, (ax, step) in enumerate(zip(axes[0], steps, strict=True)):
        for name, values in changes.items():
            ax.plot(x, values[:, i], marker=".", linewidth=0.6, alpha=0.6, color=colours[name])
            for b, members in enumerate(block_trials):
                label = name if b == 0 else None
                ax.hlines(blocks[name][b, i], members[0] - 0.4, members[-1] + 0.4, color=colours[name], linewidth=2.4,
                          label=label)  # fmt: skip
        for members in block_trials[1:]:
            ax.axvline(members[0] - 0.5, color="black", linestyle="--", linewidth=0.6, alpha=0.5)
        ax.axhline(0.0, color="tab:red", linewidth=0.9)
        ax.axhline(limit, color="tab:red", linestyle=":", linewidth=0.9)
        ax.set_title(f"step {step}", fontsize=9)
        ax.set_xlabel("trial (order of recording)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("change vs last_command (%)\nthin: each trial; thick: its block pooled")
    axes[0][-1].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path
