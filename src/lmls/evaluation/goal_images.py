"""The goal image of a simulated evaluation episode (`lmls eval --goal`).

    replica      the scripted expert run from the episode's own start; its final wrist view, pixel-exact
                 (the goal no user could photograph: the controller's demonstrator, the same start, the same
                 camera)
    independent  a second demonstration from the same start: the same expert with Gaussian noise of
                 INDEPENDENT_NOISE (Meta-World units, 1 = 1 cm a step) on every command, drawn from its own
                 stream, which the expert corrects; the task is solved, but where the object ends and where
                 the hand stops differ as they would between two people's demonstrations
    perturbed    the replica's final scene photographed from the wrist camera displaced by a random offset of
                 --goal-offset CM DEG (a uniform direction and a uniform rotation axis), the scene unchanged:
                 a goal photo taken by hand

Every goal records how far its camera is from the replica's (cm, degrees), so a report can say how different
its goals were. A task whose spec has no second demonstrator (`SimTaskSpec.independent_goals` False), and a
start from which the noisy demonstrator fails GOAL_TRIES times, fall back to `perturbed` at --goal-offset, and
the episode's record says so.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lmls import geometry

__all__ = ["GOAL_TRIES", "INDEPENDENT_NOISE", "Goal", "GoalImage", "make_goal"]

INDEPENDENT_NOISE = 0.5
"""Std of the noise on the independent demonstrator's xyz commands, Meta-World units (1 = 1 cm a step)."""
GOAL_TRIES = 3
"""Noisy demonstrations tried from one start before its goal falls back to `perturbed`."""
_GOAL_STREAM = 7_919
"""Tags the goal's random draws, so they never repeat collection's or a controller's."""


class GoalImage(str, enum.Enum):
    """How an evaluation episode's goal image is made."""

    REPLICA = "replica"
    """The scripted expert's own final view from the same start, pixel-exact."""
    INDEPENDENT = "independent"
    """The final view of an independent (noisy) demonstration from the same start."""
    PERTURBED = "perturbed"
    """The replica's final scene seen from the wrist camera displaced by --goal-offset."""


@dataclass(frozen=True)
class Goal:
    """An episode's goal image and how it was made."""

    image: np.ndarray
    """(H, W, 3) uint8."""
    solved: bool
    """Whether the demonstration behind it solved the task."""
    kind: GoalImage
    """How it was made (the fallback's kind where one was used)."""
    camera_offset_cm: float
    """Distance of its camera from the replica's, centimetres."""
    camera_offset_deg: float
    """Rotation of its camera from the replica's, degrees."""
    fallback: str | None = None
    """Why it is not of the kind asked for, or None."""

    def record(self) -> dict[str, Any]:
        """What the episode's record keeps of it."""
        return {
            "goal": self.kind.value,
            "goal_solved": self.solved,
            "goal_camera_offset_cm": round(self.camera_offset_cm, 4),
            "goal_camera_offset_deg": round(self.camera_offset_deg, 4),
            **({"goal_fallback": self.fallback} if self.fallback else {}),
        }


def make_goal(task: Any, seed: int, kind: GoalImage, offset: tuple[float, float]) -> Goal:
    """The goal image of the episode starting from `seed` (the task is left anywhere: reset it afterwards).

    `offset` is (cm, degrees) for `perturbed` and for the fallback."""
    kind = GoalImage(kind)
    max_steps = task.spec.max_steps
    replica, solved = task.expert_goal(seed, max_steps)
    if kind is GoalImage.REPLICA:
        return Goal(replica, solved, kind, 0.0, 0.0)
    if kind is GoalImage.INDEPENDENT:
        if not getattr(task.spec, "independent_goals", True):
            return _perturbed(task, seed, offset, solved, f"task {task.name} has no second demonstrator")
        replica_pose = task.camera_pose()
        for attempt in range(GOAL_TRIES):
            rng = np.random.default_rng([seed % 2**32, _GOAL_STREAM, attempt])
            image, ok = task.expert_goal(seed, max_steps, noise=INDEPENDENT_NOISE, rng=rng)
            if ok:
                pose = task.camera_pose()
                centimetres = 100.0 * float(geometry.translation_distance(pose, replica_pose))
                degrees = math.degrees(float(geometry.rotation_distance(pose, replica_pose)))
                return Goal(image, True, kind, centimetres, degrees)
        task.expert_goal(seed, max_steps)  # back to the replica's final scene for the fallback's photo
        reason = f"the noisy demonstrator failed {GOAL_TRIES} times from this start"
        return _perturbed(task, seed, offset, solved, reason)
    return _perturbed(task, seed, offset, solved, None)


def _perturbed(task: Any, seed: int, offset: tuple[float, float], solved: bool, fallback: str | None) -> Goal:
    """The replica's final scene (where the task is now) seen from the camera displaced by `offset`."""
    centimetres, degrees = offset
    rng = np.random.default_rng([seed % 2**32, _GOAL_STREAM, GOAL_TRIES])
    motion = geometry.random_offset(rng, centimetres / 100.0, math.radians(degrees))
    image = task.render_displaced(motion)
    reason = None if fallback is None else f"{fallback}: perturbed by {centimetres:g} cm, {degrees:g} degrees instead"
    return Goal(image, solved, GoalImage.PERTURBED, centimetres, degrees, reason)
