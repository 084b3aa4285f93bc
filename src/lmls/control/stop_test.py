"""When a controller that plans with the distance d(i_t, i_g) says it is done.

The paper's planner stops once d(i_t, i_g) < lambda. One threshold for every episode is a blunt test: each
goal image is another photo, and the distance at which its task is solved differs between episodes. Two
tests on the episode's own distances add to it:

- patience k: done once d has not reached a new low for k steps (the planner has stopped getting closer),
  and d < lambda where lambda is set;
- rise delta: done once d is delta above its lowest value of the episode (it has started to move away from
  the best view it reached), and that lowest value is below lambda where lambda is set.

With both set, either ends the episode. Each is a function of the distances seen so far, so an episode run
without a stop says exactly where any of them would have stopped it (`StopTest.first_stop`), which is how
`lmls stop-rule` chooses one on val evaluations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["EpisodeStop", "StopTest"]


@dataclass(frozen=True)
class StopTest:
    """A stop rule: any combination of the threshold, the patience and the rise (none: never stop)."""

    distance: float | None = None
    """lambda: d(i_t, i_g) below which the episode may end (alone: ends as soon as d < lambda)."""
    patience: int | None = None
    """k: end once d has not reached a new low for k steps."""
    rise: float | None = None
    """delta: end once d is this far above its lowest value of the episode."""

    @classmethod
    def of(cls, config: object) -> StopTest:
        """The stop test of a PlannerConfig (its stop_distance, stop_patience and stop_rise)."""
        return cls(config.stop_distance, config.stop_patience, config.stop_rise)  # type: ignore[attr-defined]

    @classmethod
    def of_record(cls, record: dict) -> StopTest:
        """The stop test of a saved planner config (eval_info.json's config.planner)."""
        return cls(record.get("stop_distance"), record.get("stop_patience"), record.get("stop_rise"))

    @property
    def never(self) -> bool:
        return self.distance is None and self.patience is None and self.rise is None

    def options(self) -> str:
        """The `lmls eval` options that set it."""
        names = (("distance", self.distance), ("patience", self.patience), ("rise", self.rise))
        return " ".join(f"--planner.stop-{n} {v:.4g}" for n, v in names if v is not None) or "(no stop)"

    def as_dict(self) -> dict[str, float | int | None]:
        return {"stop_distance": self.distance, "stop_patience": self.patience, "stop_rise": self.rise}

    def start(self) -> EpisodeStop:
        """The test's state for a new episode."""
        return EpisodeStop(self)

    def first_stop(self, distances: Sequence[float | None]) -> int | None:
        """Index of the first step at which the test ends an episode with these distances (None: no stop; a None
        distance, a controller step that computed none, never ends it and is not a low)."""
        if self.never or not len(distances):
            return None
        d = np.array([math.nan if x is None else x for x in distances], dtype=np.float64)
        valid = ~np.isnan(d)
        low = np.minimum.accumulate(np.where(valid, d, np.inf))
        previous = np.concatenate([[np.inf], low[:-1]])
        steps = np.arange(len(d))
        new_low = valid & (d < previous)
        last_low = np.maximum.accumulate(np.where(new_low, steps, -1))
        since_low = np.where(last_low >= 0, steps - last_low, steps + 1)
        threshold = self.distance if self.distance is not None else np.inf
        if self.patience is None and self.rise is None:
            stop = valid & (d < threshold)
        else:
            stop = np.zeros(len(d), dtype=bool)
            if self.patience is not None:
                stop |= valid & (since_low >= self.patience) & (d < threshold)
            if self.rise is not None:
                stop |= valid & (low < threshold) & (d > low + self.rise)
        hit = np.flatnonzero(stop)
        return int(hit[0]) if hit.size else None


class EpisodeStop:
    """A StopTest's state within one episode, updated with each step's distance."""

    def __init__(self, test: StopTest) -> None:
        self.test = test
        self.low = math.inf
        self.since_low = 0

    def update(self, distance: float | None) -> bool:
        """Whether the episode ends at this step, whose image is at `distance` from the goal."""
        if distance is None or math.isnan(distance):
            self.since_low += 1
            return False
        if distance < self.low:
            self.low, self.since_low = distance, 0
        else:
            self.since_low += 1
        test = self.test
        threshold = test.distance if test.distance is not None else math.inf
        if test.never:
            return False
        if test.patience is None and test.rise is None:
            return distance < threshold
        patient = test.patience is not None and self.since_low >= test.patience and distance < threshold
        risen = test.rise is not None and self.low < threshold and distance > self.low + test.rise
        return patient or risen
