"""How a controller's camera-frame action is executed in the simulator (`lmls eval --executor`).

servo    drive the camera to its target pose over up to `substeps` simulator steps, as a robot's
         position controller does (`SimTask.move_camera`)
command  one Meta-World step of displacement / 1 cm (`SimTask.command_for_motion`), which the hand's lag
         cuts to about half

Each takes (task, motion, close, substeps, tolerance, render=True) and returns what the task's step returns
and the simulator steps it took; `render=False` leaves the step without an image.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from lmls.registry import Registry

if TYPE_CHECKING:
    from lmls.envs.metaworld_tasks import SimTask

__all__ = ["EXECUTORS"]


def _servo(
    task: SimTask, motion: np.ndarray, close: bool | None, substeps: int, tolerance: float, render: bool = True
) -> tuple:
    return task.move_camera(motion, close, substeps, tolerance, render=render)


def _command(
    task: SimTask, motion: np.ndarray, close: bool | None, substeps: int, tolerance: float, render: bool = True
) -> tuple:
    return task.step(task.command_for_motion(motion, close), render=render), 1


EXECUTORS: Registry[Callable[..., tuple]] = Registry("executor")
EXECUTORS.add("servo", _servo)
EXECUTORS.add("command", _command)
