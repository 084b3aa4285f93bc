"""A scripted expert that grips the puck, waits for the fingers to close, then carries it.

Meta-World's push expert starts closing the fingers while the hand is still moving
down and sideways, so its demonstrations never show the hand holding still while it
grips. `CarryExpert` separates the phases: above the puck, down around it, hold while
the fingers close, then carry the puck in the plane towards `waypoint` (the goal by
default; the obstacle push's experts route it round the wall first).
"""

from __future__ import annotations

import numpy as np

__all__ = ["CARRY_Z", "GRIPPED_OPENING", "HELD_XY", "TIGHT_XY", "CarryExpert", "CorrectingExpert", "command_towards"]

CARRY_Z = 0.05
"""Hand height while carrying the puck (its height when gripping the puck on the table)."""
GRIPPED_OPENING = 0.8
"""Finger opening (Meta-World's obs[3], 1 = open) below which the puck counts as held."""
ALIGNED_XY = 0.02
"""Hand-to-puck distance in the plane, metres, at which the hand starts down around the puck."""
HELD_XY = 0.04
"""Hand-to-puck distance in the plane, metres, up to which a puck in closed fingers still counts as held
(it slips up to about 2 cm in the fingers while carried; re-gripping at ALIGNED_XY dropped it)."""
LOW_Z = 0.04
"""Hand-to-puck height, metres, at which the fingers close."""
GAIN = 10.0
"""Meta-World command per metre of position error (its experts' p = 10), clipped to [-1, 1]."""


class CarryExpert:
    """Grips the puck, then carries it to `waypoint(puck, goal)` (the goal itself here)."""

    def reset(self, seed: int) -> None:
        """Called by the task at every reset, with the reset's seed (this expert keeps no state)."""

    def waypoint(self, obj: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Where the puck should head next."""
        return goal

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        """Meta-World action [dx, dy, dz, grab] from Meta-World's 39-d observation."""
        hand, opening, obj, goal = obs[:3], obs[3], obs[4:7], obs[-3:]
        reach = HELD_XY if opening <= GRIPPED_OPENING else ALIGNED_XY  # closed fingers: the puck may have slipped
        aligned = np.linalg.norm(hand[:2] - obj[:2]) <= reach
        low = abs(hand[2] - obj[2]) <= LOW_Z
        grab = 1.0 if aligned and low else -1.0  # open on the way down, close around the puck
        if not aligned:
            target = obj + np.array([0.0, 0.0, 0.2])  # above the puck
        elif not low:
            target = obj + np.array([0.0, 0.0, 0.03])  # down around it
        else:
            target = self.grip_target(hand, opening, obj, goal)
        return command_towards(target, hand, grab)

    def grip_target(self, hand: np.ndarray, opening: float, obj: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Where the hand goes once it is around the puck: nowhere while the fingers close, then on at CARRY_Z
        by the puck's step towards `waypoint`."""
        if opening > GRIPPED_OPENING:
            return hand  # hold still while the fingers close
        step = self.waypoint(obj, goal)[:2] - obj[:2]
        return np.array([hand[0] + step[0], hand[1] + step[1], CARRY_Z])


def command_towards(target: np.ndarray, hand: np.ndarray, grab: float) -> np.ndarray:
    """Meta-World action [dx, dy, dz, grab] moving the hand towards `target` with the experts' gain."""
    delta = np.clip(GAIN * (target - hand), -1.0, 1.0)
    return np.concatenate([delta, [grab]]).astype(np.float32)


APPROACH_OFFSET = 0.015
"""Largest error, metres in the plane, of the correcting expert's approach (uniform over the disc)."""
TIGHT_XY = 0.005
"""Hand-to-puck distance in the plane, metres, the correcting expert reaches before it grips."""


class CorrectingExpert(CarryExpert):
    """Approaches the puck imprecisely, then corrects sideways at grip height before it grips.

    A closed-loop controller arrives beside the puck more often than on it, and a precise
    expert never shows what to do there: from grip height, move sideways onto the puck.
    This expert aims its approach at a point up to APPROACH_OFFSET from the puck (drawn
    from the reset's seed, so an episode is reproducible), descends there, slides onto the
    puck at grip height, and then grips and carries it as CarryExpert does. Every action is
    the expert's own, so the demonstrations stay consistent (unlike added action noise).
    """

    def __init__(self, offset: float = APPROACH_OFFSET, tight: float = TIGHT_XY) -> None:
        self.max_offset, self.tight = offset, tight
        self.offset = np.zeros(2)
        self.phase = "above"

    def reset(self, seed: int) -> None:
        """Draws this episode's approach error from `seed` and starts over."""
        rng = np.random.default_rng([int(seed) % 2**32, 77])
        angle, radius = rng.uniform(0.0, 2 * np.pi), self.max_offset * np.sqrt(rng.uniform())
        self.offset = radius * np.array([np.cos(angle), np.sin(angle)])
        self.phase = "above"

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        """Meta-World action [dx, dy, dz, grab]; the phases run above -> down -> slide -> grip."""
        hand, opening, obj, goal = obs[:3], obs[3], obs[4:7], obs[-3:]
        aim = obj + np.array([self.offset[0], self.offset[1], 0.0])
        if self.phase == "above" and np.linalg.norm(hand[:2] - aim[:2]) <= ALIGNED_XY:
            self.phase = "down"
        if self.phase == "down" and abs(hand[2] - obj[2]) <= LOW_Z:
            self.phase = "slide"
        if self.phase == "slide" and np.linalg.norm(hand[:2] - obj[:2]) <= self.tight:
            self.phase = "grip"
        grab = 1.0 if self.phase == "grip" else -1.0
        if self.phase == "above":
            target = aim + np.array([0.0, 0.0, 0.2])
        elif self.phase == "down":
            target = aim + np.array([0.0, 0.0, 0.03])
        elif self.phase == "slide":
            target = obj + np.array([0.0, 0.0, 0.03])
        else:
            target = self.grip_target(hand, opening, obj, goal)
        return command_towards(target, hand, grab)
