"""Figures a researcher looks at instead of reading tables (matplotlib, written as PNG without a display)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dlfd_lightning.files import atomic_path

# the learned model drawn boldly, each baseline in its own dashed style
_STYLES: dict[str, dict[str, Any]] = {
    "model": {"color": "tab:blue", "linewidth": 2.2},
    "last_command": {"color": "tab:red", "linestyle": "--"},
    "constant_velocity": {"color": "tab:green", "linestyle": "-."},
    "persistence": {"color": "tab:gray", "linestyle": ":"},
}


def plot_error_by_horizon(
    curves: Mapping[str, Sequence[float]], path: str | Path, title: str = "", ylabel: str = "mean position error (mm)"
) -> Path:
    """Error against horizon step for each predictor, one line each, log-scaled error axis.

    Args:
        curves: predictor name -> its error at horizon steps 1 .. H.
        path: the PNG to write (atomically: an interrupted write leaves no broken file).
        title: the figure's title.
        ylabel: what the curves measure.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")  # no display on a training server
    from matplotlib import pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for name, values in curves.items():
        steps = range(1, len(values) + 1)
        ax.plot(steps, values, label=name, marker="o" if len(values) <= 12 else None, **_STYLES.get(name, {}))
    ax.set_yscale("log")
    ax.set_xlabel("horizon step (samples ahead of t)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    target = Path(path)
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return target
