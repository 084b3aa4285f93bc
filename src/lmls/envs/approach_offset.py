"""Corrective demonstrations for any Meta-World scripted expert: an approach aimed beside the object, then
the recovery onto it.

A closed-loop controller arrives beside the object more often than on it, and a precise
expert never shows what to do there. `ApproachOffset` wraps a task's own expert: during
the approach the expert sees the object displaced in the plane by an offset drawn per
episode (uniform over a disc, from the reset's seed, so an episode is reproducible), so
it goes above and down beside the object; once its approach is over it sees the true
object and moves onto it from there. Every command is the expert's own, so the
demonstrations stay consistent (added action noise is not).

The approach is over at the first of: the expert's command has gone down (dz below
DESCENDING) and stops going down (dz above DESCENDED), or its gripper command changes
from the episode's first (it would grasp at the displaced point). `push-correct`'s expert
is the push-specific form of this idea (it slides onto the puck at grip height).

Meta-World's observation holds the first object's position at [4:7]; the knob on the
simulated Panda has no such observation and is refused by the caller.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["DESCENDED", "DESCENDING", "OBJECT_SLICE", "ApproachOffset"]

OBJECT_SLICE = slice(4, 7)
"""Where Meta-World's 39-d observation holds the first object's position (metres, world frame)."""
DESCENDING = -0.3
"""A z command (Meta-World units, 1 = 1 cm a step) below which the expert is moving down onto the object."""
DESCENDED = -0.05
"""A z command above which a descending expert has stopped going down: its approach is over."""


class ApproachOffset:
    """The wrapped expert's approach aimed up to `radius` metres beside the object, then its recovery."""

    def __init__(self, expert: Any, radius: float) -> None:
        if radius < 0:
            raise ValueError(f"radius must be >= 0 metres, got {radius}")
        self.expert, self.radius = expert, float(radius)
        self.offset = np.zeros(3)
        """This episode's displacement of the object the expert sees during its approach, metres."""
        self.approaching = True
        self.dropped_at: int | None = None
        """The step (0-based) from which the expert saw the true object, None while it approaches."""
        self._descending = False
        self._first_grip: float | None = None
        self._steps = 0

    def reset(self, seed: int) -> None:
        """Draws this episode's offset from `seed` and starts the approach over (the wrapped expert is reset
        too, where it keeps state)."""
        rng = np.random.default_rng([int(seed) % 2**32, 78])
        angle, radius = rng.uniform(0.0, 2 * np.pi), self.radius * np.sqrt(rng.uniform())
        self.offset = np.array([radius * np.cos(angle), radius * np.sin(angle), 0.0])
        self.approaching, self.dropped_at = True, None
        self._descending, self._first_grip, self._steps = False, None, 0
        reset_expert = getattr(self.expert, "reset", None)
        if reset_expert is not None:
            reset_expert(seed)

    def finished(self) -> bool:
        """The wrapped expert's own `finished()` where it has one (experts without one are done once solved)."""
        finished = getattr(self.expert, "finished", None)
        return finished is None or bool(finished())

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        """Meta-World action [dx, dy, dz, grab]: the expert's, on the displaced object while it approaches."""
        step, self._steps = self._steps, self._steps + 1
        if self.approaching:
            seen = np.array(obs, dtype=np.float64)
            seen[OBJECT_SLICE] += self.offset
            action = np.asarray(self.expert.get_action(seen))
            if self._first_grip is None:
                self._first_grip = float(action[3])
            self._descending = self._descending or action[2] < DESCENDING
            if (self._descending and action[2] > DESCENDED) or float(action[3]) != self._first_grip:
                self.approaching, self.dropped_at = False, step
            else:
                return action
        return np.asarray(self.expert.get_action(obs))
