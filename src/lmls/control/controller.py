"""The interface every controller answers: `reset()` and `act(image, goal_image) -> Action`.

Evaluation and the robot loop only ever see this, so LMLS, its ablations and
the baselines are interchangeable. An action is a relative camera transform
(the camera's motion in its own frame, OpenCV convention), a gripper command
and a done flag.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from lmls.errors import LmlsError

__all__ = ["Action", "Controller", "check_images"]


@dataclass
class Action:
    """What a controller decides for one step."""

    motion: np.ndarray
    """(4, 4) relative camera transform T_{t,t+1}, camera frame (OpenCV convention)."""
    gripper_close: bool | None = None
    """Close (True) or open (False) the gripper; None leaves it to the caller."""
    done: bool = False
    """The controller judges the goal reached (the caller should stop)."""
    info: dict[str, float] = field(default_factory=dict)
    """Diagnostics: distance to goal, chosen candidate, gripper probability, ..."""


@runtime_checkable
class Controller(Protocol):
    """A goal-image controller."""

    def reset(self, seed: int | None = None) -> None:
        """Forgets everything about the previous episode; a stochastic controller reseeds from `seed`
        (the episode's), so an episode's actions do not depend on which episodes ran before it."""

    def act(self, image: np.ndarray, goal_image: np.ndarray) -> Action:
        """The next action from the current (H, W, 3) uint8 RGB image and the goal image."""


def check_images(image: np.ndarray, goal_image: np.ndarray, expected: tuple[int, ...] | None = None) -> None:
    """Raises LmlsError unless both are (H, W, 3) uint8 of the same (and, if given, the expected) shape."""
    for name, value in (("image", image), ("goal_image", goal_image)):
        if not isinstance(value, np.ndarray) or value.ndim != 3 or value.shape[2] != 3 or value.dtype != np.uint8:
            shape = getattr(value, "shape", None)
            raise LmlsError(
                f"{name} must be an (H, W, 3) uint8 RGB array, got {shape} "
                f"{getattr(value, 'dtype', type(value).__name__)}"
            )
    if image.shape != goal_image.shape:
        raise LmlsError(f"goal_image has shape {goal_image.shape} but image has {image.shape}; they must match")
    if expected is not None and tuple(image.shape) != tuple(expected):
        raise LmlsError(
            f"images have shape {image.shape} but the model was trained on {tuple(expected)}; "
            "render or resize them to match"
        )
