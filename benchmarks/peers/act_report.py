"""The ACT comparison's tables (Markdown) and plots (PNG): the error by step, and each run's training curve."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from dlfd_lightning.apps.cv.collect import WORST_LIMIT
from dlfd_lightning.apps.runs import markdown_table

STEP_HEADER = ["step", "predictor", "error (mm)", "vs last_command", "95% CI (trials)", "worst trial", "trials won"]
VERSUS_HEADER = ["step", "package", "best ACT", "package vs it", "95% CI (trials)", "trials ACT wins"]
COST_HEADER = ["fold", "predictor", "training wall time", "epochs (chosen)", "val error (mm)",
               "val change, last 10 epochs", "step p50 / p99"]  # fmt: skip


def _pct(value: float) -> str:
    return f"{100 * value:+.1f}%"


def _step_rows(records: Sequence[Mapping[str, Any]]) -> list[list[str]]:
    rows = []
    for r in sorted(records, key=lambda r: r["step"]):
        worst = f"{_pct(r['worst_change'])} ({r['worst_trial']})"
        rows.append([
            str(r["step"]), r["predictor"], f"{r['error_mm']:.4g}", _pct(r["change"]),
            f"{_pct(r['ci_low'])} .. {_pct(r['ci_high'])}",
            f"**{worst}**" if r["worst_change"] > WORST_LIMIT else worst, f"{100 * r['won']:.0f}%",
        ])  # fmt: skip
    return rows


def _cost_rows(costs: Mapping[str, Any]) -> list[list[str]]:
    """One row per fold and predictor; ``costs`` is one fold's (predictor -> cost) or folds of them."""
    folds = costs if all(k.startswith("fold") for k in costs) else {"": costs}
    rows = []
    for fold, per in folds.items():
        for name, c in per.items():
            epochs = f"{c['epochs']:.0f} ({c['best_epoch']:.0f})" if "epochs" in c else ""
            rows.append([
                fold, name, f"{c['train_s'] / 60:.1f} min" if "train_s" in c else "", epochs,
                f"{c['val_error_mm']:.4g}" if "val_error_mm" in c else "",
                _pct(c["last_change"]) if "last_change" in c else "",
                f"{c['p50_ms']:.2f} / {c['p99_ms']:.2f} ms" if "p50_ms" in c else "",
            ])  # fmt: skip
    return rows


def report_lines(
    records: Sequence[Mapping[str, Any]], against: Sequence[Mapping[str, Any]], costs: Mapping[str, Any]
) -> list[str]:
    """The Markdown tables: per step and predictor, the package against the best ACT of its kind, the costs."""
    versus_rows = [
        [str(r["step"]), r["package"], r["best_peer"], _pct(r["change"]),
         f"{_pct(r['ci_low'])} .. {_pct(r['ci_high'])}", ", ".join(map(str, r["peer_wins"])) or "none"]
        for r in against
    ]  # fmt: skip
    return [
        *markdown_table(STEP_HEADER, _step_rows(records)), "",
        "Like against like: the raw package model against raw ACT, the shipped predictor against ACT with the same "
        "online rule (chosen on ACT's own validation windows).", "",
        *markdown_table(VERSUS_HEADER, versus_rows), "",
        *markdown_table(COST_HEADER, _cost_rows(costs)),
    ]  # fmt: skip


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_steps(records: Sequence[Mapping[str, Any]], path: Path, title: str) -> None:
    """Mean position error by step of every predictor (PNG)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for name in dict.fromkeys(r["predictor"] for r in records):
        mine = [r for r in records if r["predictor"] == name]
        ax.plot([r["step"] for r in mine], [r["error_mm"] for r in mine], marker="o", label=name)
    ax.set_xlabel("step ahead (40 ms each)")
    ax.set_ylabel("mean position error (mm)")
    ax.set_yscale("log")  # persistence is 10x the others at step 1
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    part = path.with_name(path.stem + ".part.png")
    fig.savefig(part, dpi=120)
    plt.close(fig)
    part.replace(path)


def plot_curve(
    train: Sequence[tuple[float, float]], val: Sequence[tuple[float, float]], chosen: float, path: Path, title: str
) -> None:
    """ACT's training loss and validation error by epoch, the chosen checkpoint marked (PNG)."""
    plt = _pyplot()
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.4, 5.0), sharex=True)
    top.plot([e for e, _ in train], [v for _, v in train], lw=0.8)
    top.set_yscale("log")
    top.set_ylabel("training loss (L1 + KL)")
    bottom.plot([e for e, _ in val], [v for _, v in val], marker="o")
    bottom.axvline(chosen, color="gray", ls="--", label=f"chosen: epoch {chosen:.0f}")
    bottom.set_ylabel("validation error (mm)")
    bottom.set_xlabel("epoch")
    bottom.legend(fontsize=8)
    top.set_title(title, fontsize=9)
    fig.tight_layout()
    part = path.with_name(path.stem + ".part.png")
    fig.savefig(part, dpi=120)
    plt.close(fig)
    part.replace(path)
