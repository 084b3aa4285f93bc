"""`lmls eval --oracle-distance N`: the planner's candidates scored by the simulator instead of by d and F.

At every step, N of the checkpoint's candidate actions (drawn per episode and step) are each executed from a
snapshot of the simulation, with the controller's own gripper decision, and scored by Meta-World's shaped
reward at the state they reach (its measure of the task's progress); the simulation is put back and the
best one is executed. The controller still decides the gripper and when to stop. Against the plain
evaluation of the same checkpoint on the same starts, this separates the learned distance and dynamics
(which the oracle replaces) from the candidates, the executor, the gripper and the stop (which it keeps).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from lmls.errors import ConfigError

__all__ = ["oracle_motion"]


def oracle_motion(
    task: Any,
    controller: Any,
    close: bool | None,
    count: int,
    rng: np.random.Generator,
    execute: Callable[[np.ndarray], tuple],
) -> tuple[np.ndarray, float]:
    """(the motion of the best of `count` random candidates by the reward it reaches, that reward).
    `execute(motion)` runs one candidate from the current state (the executor's (step, simulator steps))."""
    if not hasattr(task, "snapshot") or not hasattr(controller, "candidate_motion"):
        raise ConfigError(
            "--oracle-distance needs a Meta-World task and an LMLS checkpoint (it scores the checkpoint's candidate "
            "actions in the simulator)"
        )
    indices = rng.choice(len(controller.candidates), size=min(count, len(controller.candidates)), replace=False)
    start = task.snapshot()
    best_motion, best_reward = None, -np.inf
    for index in indices:
        motion = controller.candidate_motion(int(index))
        step, _ = execute(motion)
        task.restore(start)
        if step.reward > best_reward:
            best_motion, best_reward = motion, float(step.reward)
    assert best_motion is not None
    return best_motion, best_reward
