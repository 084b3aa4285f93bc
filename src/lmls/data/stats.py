"""Feature statistics in LeRobot's format: min, max, mean, std, count, q01..q99.

Vectors get per-dimension stats of shape (D,), scalars (1,); camera features get
per-channel stats of shape (3, 1, 1) on a [0, 1] scale, from sampled frames
(LeRobot, `compute_stats.py`). Episode stats are merged with a count-weighted
mean and the parallel variance formula; quantiles are count-weighted averages,
as LeRobot aggregates them.
"""

from __future__ import annotations

import numpy as np

__all__ = ["QUANTILES", "aggregate_stats", "compute_image_stats", "compute_stats", "sample_frame_indices"]

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
_QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)

Stats = dict[str, np.ndarray]


def compute_stats(values: np.ndarray) -> Stats:
    """Stats of (N,) or (N, D) values over the first axis."""
    x = np.asarray(values, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    stats = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0),
        "std": x.std(0),
        "count": np.array([len(x)], dtype=np.int64),
    }
    for key, q in zip(_QUANTILE_KEYS, QUANTILES, strict=True):
        stats[key] = np.quantile(x, q, axis=0)
    return stats


def sample_frame_indices(length: int, max_samples: int = 100) -> np.ndarray:
    """Evenly spaced frame indices, at most `max_samples` of them."""
    return np.unique(np.linspace(0, length - 1, min(length, max_samples)).round().astype(int))


def compute_image_stats(frames: np.ndarray) -> Stats:
    """Per-channel stats (3, 1, 1) in [0, 1] of (n, H, W, 3) uint8 frames (already sampled).

    Cheap: uint8 pixels have 256 values, so everything comes from a per-channel
    histogram. min, max, mean and std are exact; a quantile is the first grey level
    whose cumulative share reaches it (within 1/255 of np.quantile's interpolation).
    """
    frames = np.asarray(frames, dtype=np.uint8)
    values = np.arange(256, dtype=np.float64) / 255.0
    hist = np.stack([np.bincount(frames[..., c].reshape(-1), minlength=256) for c in range(3)]).astype(np.float64)
    total = hist.sum(1, keepdims=True)
    mean = (hist * values).sum(1) / total[:, 0]
    std = np.sqrt(np.maximum((hist * values**2).sum(1) / total[:, 0] - mean**2, 0.0))
    cdf = np.cumsum(hist, axis=1) / total
    present = hist > 0
    out = {
        "min": values[np.argmax(present, axis=1)],
        "max": values[255 - np.argmax(present[:, ::-1], axis=1)],
        "mean": mean,
        "std": std,
    }
    for key, q in zip(_QUANTILE_KEYS, QUANTILES, strict=True):
        out[key] = values[np.argmax(cdf >= q, axis=1)]
    out = {k: v.reshape(3, 1, 1) for k, v in out.items()}
    out["count"] = np.array([len(frames)], dtype=np.int64)
    return out


def aggregate_stats(per_episode: list[Stats]) -> Stats:
    """Merges stats of disjoint parts into the stats of the whole."""
    counts = np.array([s["count"][0] for s in per_episode], dtype=np.float64)
    weights = counts / counts.sum()
    shape = per_episode[0]["mean"].shape
    w = weights.reshape(-1, *([1] * len(shape)))
    means = np.stack([s["mean"] for s in per_episode])
    mean = (w * means).sum(0)
    variance = (w * (np.stack([s["std"] for s in per_episode]) ** 2 + (means - mean) ** 2)).sum(0)
    out = {
        "min": np.min(np.stack([s["min"] for s in per_episode]), 0),
        "max": np.max(np.stack([s["max"] for s in per_episode]), 0),
        "mean": mean,
        "std": np.sqrt(np.maximum(variance, 0.0)),
        "count": np.array([int(counts.sum())], dtype=np.int64),
    }
    for key in _QUANTILE_KEYS:
        if all(key in s for s in per_episode):
            out[key] = (w * np.stack([s[key] for s in per_episode])).sum(0)
    return out
