"""Diagnostics that execute the planner's candidates in the simulator: `lmls eval --oracle-distance N` and
`lmls eval --true-dynamics N`.

At every step, N of the checkpoint's candidate actions (drawn per episode and step) are each executed from a
snapshot of the simulation, with the controller's own gripper decision; the simulation is put back and the
best one is executed. The controller still decides the gripper and when to stop.

- `--oracle-distance` scores each candidate by Meta-World's shaped reward at the state it reaches (its
  measure of the task's progress): it replaces both the learned distance d and the dynamics F.
- `--true-dynamics` renders the image each candidate reaches and scores it by the learned distance
  d(i, i_g) = -cos(i, i_g) of that image: it replaces F alone. It also records how F ranks the same
  candidates (`FitOfF`): the rank correlation between F's predicted distances and the reached images'
  distances, and how much worse, in d, F's pick reaches than the best of them.

Against the plain evaluation of the same checkpoint on the same starts: a true-dynamics run that succeeds
where the plain one fails puts the failure in F; one that fails as the plain one does, while the
oracle-distance run succeeds, puts it in d.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import spearmanr

from lmls.errors import ConfigError

__all__ = ["FitOfF", "fit_record", "oracle_motion", "summarise_fits", "true_dynamics_motion"]


def _executed(
    task: Any, controller: Any, count: int, rng: np.random.Generator, execute: Callable[[np.ndarray], tuple], flag: str
) -> tuple[np.ndarray, list[np.ndarray], list[Any]]:
    """(the candidates' indices, their motions, the step each reaches) for `count` random candidates, each run
    by `execute(motion)` from the current state, which is put back after each."""
    if not hasattr(task, "snapshot") or not hasattr(controller, "candidate_motion"):
        raise ConfigError(
            f"{flag} needs a Meta-World task and an LMLS checkpoint (it executes the checkpoint's candidate "
            "actions in the simulator)"
        )
    indices = rng.choice(len(controller.candidates), size=min(count, len(controller.candidates)), replace=False)
    start = task.snapshot()
    motions, reached = [], []
    for index in indices:
        motion = controller.candidate_motion(int(index))
        step, _ = execute(motion)
        task.restore(start)
        motions.append(motion)
        reached.append(step)
    return indices, motions, reached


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
    _, motions, reached = _executed(task, controller, count, rng, execute, "--oracle-distance")
    rewards = [float(step.reward) for step in reached]
    best = int(np.argmax(rewards))
    return motions[best], rewards[best]


@dataclass(frozen=True)
class FitOfF:
    """How F's one-step predictions rank the candidates a true-dynamics step executed."""

    rank_correlation: float
    """Spearman's rho between F's predicted distances and the reached images' distances d (1: the same order;
    nan where either is constant)."""
    regret: float
    """d of the image F's pick among them reaches minus the smallest d reached (0: F picks the best)."""
    picks_best: bool
    """Whether F's pick is the candidate that reaches the smallest d."""


def true_dynamics_motion(
    task: Any,
    controller: Any,
    predicted: np.ndarray | None,
    goal_image: np.ndarray,
    count: int,
    rng: np.random.Generator,
    execute: Callable[[np.ndarray], tuple],
) -> tuple[np.ndarray, float, FitOfF]:
    """(the motion of the best of `count` random candidates by the learned distance of the image it reaches,
    that distance, how F ranks the same candidates). `predicted` is F's predicted distance of every candidate
    from the current state (the step's `candidate_distances`); `execute(motion)` runs one candidate from the
    current state and renders the image it reaches."""
    if predicted is None or not hasattr(controller, "image_distances"):
        raise ConfigError("--true-dynamics needs an LMLS checkpoint (it scores images by the learned distance)")
    indices, motions, reached = _executed(task, controller, count, rng, execute, "--true-dynamics")
    true = controller.image_distances(np.stack([step.image for step in reached]), goal_image)
    predicted = np.asarray(predicted)[indices]
    best, pick = int(np.argmin(true)), int(np.argmin(predicted))
    constant = np.ptp(true) == 0 or np.ptp(predicted) == 0
    rho = float("nan") if constant else float(spearmanr(predicted, true).statistic)
    fit = FitOfF(rho, float(true[pick] - true[best]), pick == best)
    return motions[best], float(true[best]), fit


def fit_record(phase: str, fit: FitOfF) -> list:
    """One step's FitOfF as an episode record stores it: [phase, rho (None for nan), regret, picks_best]."""
    rho = fit.rank_correlation if np.isfinite(fit.rank_correlation) else None
    return [phase, rho, round(fit.regret, 6), fit.picks_best]


def summarise_fits(episodes: list[list[list]]) -> dict[str, dict[str, float | int | None]]:
    """The evaluation's true-dynamics steps (each episode's `fit_record`s), overall ("overall") and per phase: their
    count, mean rho, mean regret, and the share where F picks the best."""

    def summary(rows: list[list]) -> dict[str, float | int | None]:
        rhos = [row[1] for row in rows if row[1] is not None]
        return {
            "steps": len(rows),
            "rank_correlation": float(np.mean(rhos)) if rhos else None,
            "regret": float(np.mean([row[2] for row in rows])) if rows else None,
            "picks_best": float(np.mean([row[3] for row in rows])) if rows else None,
        }

    rows = [row for episode in episodes for row in episode]
    phases = sorted({row[0] for row in rows})
    return {"overall": summary(rows), **{phase: summary([row for row in rows if row[0] == phase]) for phase in phases}}
