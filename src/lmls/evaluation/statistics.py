"""Success rates with honest uncertainty.

One evaluation (one trained run, n episodes) gets the Wilson score interval of its k/n
(`scipy.stats.binomtest(k, n).proportion_ci(method="wilson")`).

A bench cell trains S runs (seeds) and evaluates each on the same n starts. Its 150 episodes are not 150
independent trials: runs differ from each other far more than binomial noise says (6, 5 and 27 of 50 happens),
so a pooled Wilson interval is too narrow. `seed_interval` is a hierarchical bootstrap: draw S seeds with
replacement, then each drawn seed's rate from its Jeffreys posterior Beta(k + 1/2, n - k + 1/2) (the episode
level: a smoothed resample of its n episodes, which keeps a 0/50 seed from having no uncertainty), and take the
2.5 and 97.5 percentiles of the mean rate (widened to hold the estimate, as at 0 of n). With few seeds it is
wide, as it should be.

Two methods on one task are compared on the same starts and goals, so their difference is paired:
`paired_difference` resamples the seeds of each method and, shared by both, the starts, and gives the
percentile interval of (rate of A - rate of B). "A is better" only when that interval excludes zero.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["BOOTSTRAP_DRAWS", "Interval", "paired_difference", "seed_interval", "verdict", "wilson_interval"]

BOOTSTRAP_DRAWS = 10_000
"""Bootstrap resamples of every interval (fixed random stream: the same outcomes give the same interval)."""


def wilson_interval(successes: int, trials: int) -> tuple[float, float]:
    """95% Wilson score interval of successes/trials; (0, 1) for no trials."""
    from scipy.stats import binomtest

    if trials <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, {trials}], got {successes}")
    ci = binomtest(int(successes), int(trials)).proportion_ci(confidence_level=0.95, method="wilson")
    p = successes / trials
    return max(0.0, min(p, float(ci.low))), min(1.0, max(p, float(ci.high)))  # the interval always holds p


@dataclass(frozen=True)
class Interval:
    """An estimate and its 95% interval."""

    estimate: float
    low: float
    high: float

    def excludes_zero(self) -> bool:
        return self.low > 0.0 or self.high < 0.0

    def as_list(self) -> list[float]:
        return [self.low, self.high]


def seed_interval(successes: Sequence[int], episodes: Sequence[int], seed: int = 0) -> Interval:
    """The mean of the seeds' success rates and its hierarchical bootstrap 95% interval (seeds, then episodes)."""
    k, n = np.asarray(successes, float), np.asarray(episodes, float)
    if k.size == 0 or (n <= 0).any() or (k < 0).any() or (k > n).any():
        raise ValueError(f"need at least one seed with 0 <= successes <= episodes > 0, got {successes} of {episodes}")
    rng = np.random.default_rng(seed)
    drawn = rng.integers(0, k.size, size=(BOOTSTRAP_DRAWS, k.size))
    rates = rng.beta(k[drawn] + 0.5, n[drawn] - k[drawn] + 0.5)
    means = rates.mean(axis=1)
    low, high = np.percentile(means, [2.5, 97.5])
    estimate = float((k / n).mean())
    # the interval holds the estimate: at 0/n the Jeffreys draws are tiny but never 0 (the Jeffreys interval's own
    # convention puts its bound there too)
    return Interval(estimate, min(float(low), estimate), max(float(high), estimate))


def verdict(difference: Interval, seeds: int) -> str:
    """What a paired difference of A minus B says: "better" or "worse" only when its interval excludes zero,
    and nothing with fewer than 2 seeds a side (one seed says nothing of the spread between seeds)."""
    if seeds < 2:
        return "not called: fewer than 2 seeds"
    return "better" if difference.low > 0 else "worse" if difference.high < 0 else "not distinguishable"


def paired_difference(a: np.ndarray, b: np.ndarray, seed: int = 0, same_runs: bool = False) -> Interval:
    """Rate of A minus rate of B with a paired hierarchical bootstrap 95% interval.

    `a` (S_a, n) and `b` (S_b, n) hold 0/1 outcomes of each seed's run on the same n starts (column j is start j
    for both). Each draw resamples A's seeds, B's seeds and, for both at once, the starts. `same_runs`: row i of
    `a` and of `b` are the same trained run evaluated two ways (another stop test, another goal photo), so a
    draw resamples the runs once for both, as it does the starts."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or a.shape[1] == 0 or not a.size or not b.size:
        raise ValueError(f"need (seeds, starts) outcomes on the same starts, got shapes {a.shape} and {b.shape}")
    if same_runs and a.shape != b.shape:
        raise ValueError(f"same_runs needs one row per run on both sides, got shapes {a.shape} and {b.shape}")
    rng = np.random.default_rng(seed)
    n = a.shape[1]
    estimate = float(a.mean() - b.mean())
    differences = np.empty(BOOTSTRAP_DRAWS)
    for i in range(0, BOOTSTRAP_DRAWS, 1000):  # in blocks: (1000, n) index arrays, not (10000, S, n)
        m = min(1000, BOOTSTRAP_DRAWS - i)
        starts = rng.integers(0, n, size=(m, n))
        seeds_a = rng.integers(0, a.shape[0], size=(m, a.shape[0]))
        seeds_b = seeds_a if same_runs else rng.integers(0, b.shape[0], size=(m, b.shape[0]))
        per_start_a = a[seeds_a].mean(axis=1)  # (m, n): the drawn seeds' mean outcome at each start
        per_start_b = b[seeds_b].mean(axis=1)
        rows = np.arange(m)[:, None]
        differences[i : i + m] = (per_start_a[rows, starts] - per_start_b[rows, starts]).mean(axis=1)
    low, high = np.percentile(differences, [2.5, 97.5])
    return Interval(estimate, float(low), float(high))
