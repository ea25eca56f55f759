"""LeRobot's dataset statistics, computed as LeRobot computes them, for :mod:`~dlfd_lightning.data.lerobot.writer`.

Per feature: min, max, mean, std, count and the quantiles q01, q10, q50, q90, q99 over the frames (exact where
LeRobot's come from a histogram); images per channel in [0, 1]; episodes aggregated by LeRobot's rule.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Final

import numpy as np

__all__ = ["QUANTILES", "aggregate_stats", "feature_stats", "image_stats", "plain_stats"]

QUANTILES: Final = (0.01, 0.10, 0.50, 0.90, 0.99)


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's statistics of an (N, ...) array over its first axis: min, max, mean, std, count, quantiles."""
    values = np.asarray(values, dtype=np.float64)
    stats = {
        "min": values.min(axis=0),
        "max": values.max(axis=0),
        "mean": values.mean(axis=0),
        "std": values.std(axis=0),
        "count": np.array([len(values)]),
    }
    for q in QUANTILES:
        stats[f"q{round(q * 100):02d}"] = np.quantile(values, q, axis=0)
    return stats


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of (K, H, W, 3) uint8 frames in [0, 1], shaped (3, 1, 1) as LeRobot's.

    Every 4th pixel in each direction (LeRobot too downsamples the frames before its statistics): exact
    quantiles of every pixel would cost more than the encoding.
    """
    small = frames[:, ::4, ::4]  # (K, H/4, W/4, 3)
    pixels = small.reshape(-1, small.shape[-1]).astype(np.float64) / 255.0  # (K H W / 16, 3)
    stats = feature_stats(pixels)
    out = {k: (v if k == "count" else v.reshape(-1, 1, 1)) for k, v in stats.items()}
    out["count"] = np.array([len(frames)])
    return out


def aggregate_stats(per_episode: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """LeRobot's aggregation of episodes' statistics: weighted means, pooled variance, extreme min/max."""
    counts = np.array([float(s["count"][0]) for s in per_episode])
    weights = counts / counts.sum()
    mean = sum(w * s["mean"] for w, s in zip(weights, per_episode, strict=True))
    variance = sum(w * (s["std"] ** 2 + (s["mean"] - mean) ** 2) for w, s in zip(weights, per_episode, strict=True))
    out = {
        "min": np.min([s["min"] for s in per_episode], axis=0),
        "max": np.max([s["max"] for s in per_episode], axis=0),
        "mean": mean,
        "std": np.sqrt(variance),
        "count": np.array([int(counts.sum())]),
    }
    for q in QUANTILES:
        key = f"q{round(q * 100):02d}"
        out[key] = sum(w * s[key] for w, s in zip(weights, per_episode, strict=True))
    return out


def plain_stats(stats: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """The statistics as JSON's lists."""
    return {k: np.asarray(v).tolist() for k, v in stats.items()}
