"""When a scripted expert's run ends: shared by `collect` (which records it) and the goal images of `eval`."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["SettleAfterSolved", "expert_finished", "noisy_command", "run_expert"]


def expert_finished(task: Any) -> bool:
    """Whether the task's expert has nothing left to do (experts without a `finished()` are done once solved)."""
    finished = getattr(task.expert, "finished", None)
    return finished is None or bool(finished())


class SettleAfterSolved:
    """Ends a run `settle_steps` steps after the first step that solved the task with its expert finished."""

    def __init__(self, task: Any, settle_steps: int) -> None:
        self.task, self.settle_steps = task, settle_steps
        self.steps = 0
        """Steps counted so far."""
        self.solved_at: int | None = None
        """The step (1-based) that solved the task with the expert finished, None before."""

    def over(self, step: Any) -> bool:
        """Counts `step` (the run's latest, with a `success` flag); whether the run ends after it."""
        self.steps += 1
        if step.success and self.solved_at is None and expert_finished(self.task):
            self.solved_at = self.steps
        return self.solved_at is not None and self.steps - self.solved_at >= self.settle_steps


def noisy_command(command: np.ndarray, noise: float, rng: np.random.Generator | None) -> np.ndarray:
    """The expert's `command` with Gaussian noise of std `noise` (Meta-World units) drawn from `rng` on its xyz
    part, clipped to [-1, 1]; the command itself (a copy) when `noise` is 0."""
    action = np.array(command)  # a copy in the command's own dtype, as the simulator receives it
    if noise > 0:
        if rng is None:
            raise ValueError("noise needs an rng")
        action[:3] += rng.normal(0.0, noise, size=3)
    return np.clip(action, -1.0, 1.0)


def run_expert(
    task: Any, seed: int, max_steps: int, settle_steps: int, noise: float = 0.0, rng: np.random.Generator | None = None
) -> bool:
    """Runs the task's expert from the start of `seed` without rendering until `SettleAfterSolved` ends it (or
    `max_steps` pass); returns whether the last step solved the task. The task is left in the final state, for
    the caller to render its goal view. With `noise` > 0, Gaussian noise of that std drawn from `rng` is added
    to the xyz part of every command (the expert corrects it, as a second demonstrator's hand would differ)."""
    task.reset(seed)
    end, step = SettleAfterSolved(task, settle_steps), None
    for _ in range(max_steps):
        step = task.step(noisy_command(task.expert_action(), noise, rng), render=False)
        if end.over(step):
            break
    return bool(step is not None and step.success)
