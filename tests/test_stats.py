"""Feature statistics: the histogram image stats equal direct computation; aggregation is exact."""

from __future__ import annotations

import numpy as np

from lmls.data.stats import aggregate_stats, compute_image_stats, compute_stats


def test_image_stats_match_direct_computation() -> None:
    frames = np.random.default_rng(0).integers(3, 250, size=(7, 20, 30, 3), dtype=np.uint8)
    stats = compute_image_stats(frames)
    direct = compute_stats(frames.reshape(-1, 3) / 255.0)
    for key in ("min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99"):
        assert stats[key].shape == (3, 1, 1)
        tolerance = 1e-9 if key in ("min", "max", "mean", "std") else 1 / 255 + 1e-9  # one grey level
        np.testing.assert_allclose(stats[key].ravel(), direct[key], atol=tolerance, err_msg=key)
    assert stats["count"].tolist() == [7]


def test_aggregated_stats_equal_the_stats_of_the_whole() -> None:
    rng = np.random.default_rng(1)
    parts = [rng.normal(loc=k, size=(10 + 5 * k, 4)) for k in range(3)]
    merged = aggregate_stats([compute_stats(p) for p in parts])
    whole = compute_stats(np.concatenate(parts))
    for key in ("min", "max", "mean", "std"):
        np.testing.assert_allclose(merged[key], whole[key], atol=1e-12)
    assert merged["count"].tolist() == [45]
