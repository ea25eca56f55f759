"""A cross-validation's figures by trial index: how the change against the baseline drifts with recording order.

Trials are numbered as recorded, so a gain that falls with the trial's index is one a user meets as the next
demonstrations come in. :func:`drift_table` cuts the scored trials, in order, into blocks (a forward scheme's
folds) and gives each block's pooled change against the baseline and its worst trial, per predictor and step;
:func:`~dlfd_lightning.evaluation.cv_plots.plot_drift` draws the same by trial.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from dlfd_lightning.apps.runs import markdown_table

DRIFT_PREDICTORS = ("shipped", "model", "gated", "adapted_gated", "adapted_offset_gated", "blank")
"""The predictors the drift table and plot show, where the report holds them."""


def trial_blocks(trials: Sequence[int], block: int) -> list[list[int]]:
    """The scored ``trials``, ascending, in consecutive groups of ``block`` (the last may be shorter)."""
    ordered = sorted(int(t) for t in trials)
    return [ordered[k : k + block] for k in range(0, len(ordered), block)]


def block_changes(
    trials: np.ndarray, sums: np.ndarray, reference: np.ndarray, blocks: Sequence[Sequence[int]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each block's pooled change and its worst trial's, from (T,) trials and (T, H) summed errors.

    Returns:
        (B, H) the pooled change of each block, (B, H) its worst trial's change, (B, H) that trial.
    """
    per_trial = sums / np.maximum(reference, 1e-300) - 1.0  # (T, H)
    pooled, worst, which = [], [], []
    for members in blocks:
        rows = np.flatnonzero(np.isin(trials, members))
        pooled.append(sums[rows].sum(0) / reference[rows].sum(0) - 1.0)
        index = rows[np.argmax(per_trial[rows], axis=0)]  # (H,)
        worst.append(per_trial[index, np.arange(sums.shape[1])])
        which.append(trials[index])
    return np.array(pooled), np.array(worst), np.array(which)


def drift_table(
    trials: np.ndarray,
    sums: Mapping[str, np.ndarray],
    reference: np.ndarray,
    steps: Sequence[int],
    block: int,
) -> list[str]:
    """The Markdown lines of the drift table: a row per block and predictor, the change (worst trial) per step."""
    blocks = trial_blocks(trials.tolist(), block)
    rows = []
    for members in blocks:
        for name in (n for n in DRIFT_PREDICTORS if n in sums):
            pooled, worst, which = block_changes(trials, sums[name], reference, [members])
            cells = [
                f"{100 * pooled[0, s - 1]:+.1f}% ({100 * worst[0, s - 1]:+.1f}%, {which[0, s - 1]})" for s in steps
            ]
            rows.append([f"{members[0]}-{members[-1]}", name, *cells])
    return markdown_table(["trials", "predictor", *(f"step {s}: change (worst trial)" for s in steps)], rows)
