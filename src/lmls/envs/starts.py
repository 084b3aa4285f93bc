"""The streams of simulated starts: which seeds collection, tuning and reporting draw their episodes from.

A start is the random configuration (object, goal, hand) a task resets to from an integer seed. Attempt k of a
stream with base seed b resets from `episode_seed(b, k)` (a SeedSequence of [b, k]), so streams with different
base seeds never share a seed and, in practice, never a configuration (tests/test_starts.py checks Meta-World's
actual starts). There are three:

    collection  base seed 0 by default (`lmls collect --seed`): the demonstrations
    val         base seed 1000: the starts every lever, default and checkpoint rule is chosen on
    test        base seed 2000: the starts results are reported on, evaluated once per configuration
"""

from __future__ import annotations

import enum

import numpy as np

__all__ = ["SPLIT_SEEDS", "Split", "episode_seed"]


class Split(str, enum.Enum):
    """Which evaluation starts an evaluation runs on."""

    VAL = "val"
    """The starts to tune on (levers, defaults, epochs, checkpoint rules)."""
    TEST = "test"
    """The starts to report on, used once per reported configuration."""


SPLIT_SEEDS = {Split.VAL: 1000, Split.TEST: 2000}
"""Base seed of each split's stream of starts."""


def episode_seed(seed: int, attempt: int) -> int:
    """The reset seed of attempt `attempt` under base seed `seed`."""
    return int(np.random.SeedSequence([seed, attempt]).generate_state(1)[0])
