"""A scripted expert that grips the puck, waits for the fingers to close, then carries it.

Meta-World's push expert starts closing the fingers while the hand is still moving
down and sideways, so its demonstrations never show the hand holding still while it
grips. `CarryExpert` separates the phases: above the puck, down around it, hold while
the fingers close, then carry the puck in the plane towards `waypoint` (the goal by
default; the obstacle push's experts route it round the wall first).
"""

from __future__ import annotations

import numpy as np

__all__ = ["CARRY_Z", "GRIPPED_OPENING", "CarryExpert"]

CARRY_Z = 0.05
"""Hand height while carrying the puck (its height when gripping the puck on the table)."""
GRIPPED_OPENING = 0.8
"""Finger opening (Meta-World's obs[3], 1 = open) below which the puck counts as held."""
ALIGNED_XY = 0.02
"""Hand-to-puck distance in the plane, metres, at which the hand starts down around the puck."""
LOW_Z = 0.04
"""Hand-to-puck height, metres, at which the fingers close."""
GAIN = 10.0
"""Meta-World command per metre of position error (its experts' p = 10), clipped to [-1, 1]."""


class CarryExpert:
    """Grips the puck, then carries it to `waypoint(puck, goal)` (the goal itself here)."""

    def waypoint(self, obj: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Where the puck should head next."""
        return goal

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        """Meta-World action [dx, dy, dz, grab] from Meta-World's 39-d observation."""
        hand, opening, obj, goal = obs[:3], obs[3], obs[4:7], obs[-3:]
        aligned = np.linalg.norm(hand[:2] - obj[:2]) <= ALIGNED_XY
        low = abs(hand[2] - obj[2]) <= LOW_Z
        grab = 1.0 if aligned and low else -1.0  # open on the way down, close around the puck
        if not aligned:
            target = obj + np.array([0.0, 0.0, 0.2])  # above the puck
        elif not low:
            target = obj + np.array([0.0, 0.0, 0.03])  # down around it
        elif opening > GRIPPED_OPENING:
            target = hand  # hold still while the fingers close
        else:
            step = self.waypoint(obj, goal)[:2] - obj[:2]
            target = np.array([hand[0] + step[0], hand[1] + step[1], CARRY_Z])
        delta = np.clip(GAIN * (target - hand), -1.0, 1.0)
        return np.concatenate([delta, [grab]]).astype(np.float32)
