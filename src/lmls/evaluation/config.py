"""What `lmls eval` runs, torch-free (the CLI builds its help from it)."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import tyro

from lmls.control.config import PlannerConfig, PolicyConfig
from lmls.control.loading import CONTROLLERS
from lmls.envs.metaworld_tasks import TASKS
from lmls.envs.starts import SPLIT_SEEDS, Split
from lmls.errors import ConfigError
from lmls.evaluation.executors import EXECUTORS
from lmls.evaluation.goal_images import GoalImage

__all__ = ["EvalConfig", "check_protocol", "choice"]


@dataclass
class EvalConfig:
    """Evaluate a checkpoint closed-loop in the simulator from the wrist camera."""

    checkpoint: Annotated[Path, tyro.conf.Positional]
    """Checkpoint folder, or a run folder (its checkpoints/last)."""
    task: str = "push"
    """Simulated task to evaluate on."""
    episodes: int = 50
    """Evaluation episodes (starts)."""
    split: Split = Split.VAL
    """Evaluation starts: val (base seed 1000: tune levers, defaults and checkpoint rules on these) or test
    (base seed 2000: report on these, once per configuration). Collection's starts (base seed 0 by default)
    are neither."""
    goal: GoalImage = GoalImage.INDEPENDENT
    """Goal images: replica (the scripted expert's own end view from the same start, pixel-exact), independent
    (the end view of a second, noisy demonstration from the same start) or perturbed (the replica's end scene
    seen from the wrist camera displaced by --goal-offset)."""
    goal_offset: tuple[float, float] = (1.0, 2.0)
    """perturbed goals (and independent's fallback): the camera's displacement, centimetres and degrees, each in
    a random direction."""
    max_steps: int = 300
    """Controller steps per episode: it ends there unless the controller says it is done first (success_end is
    whether the task is solved then)."""
    controller: str | None = None
    """Controller: None for the checkpoint's own method (lmls, bc, ibc, iql), random (random training actions) or
    neighbours (an LMLS checkpoint planned without F: recorded next states of its nearest training states)."""
    out: Path | None = None
    """Output folder (default: <run>/eval-<task>-<controller>)."""
    videos: int = 3
    """Episodes to save as MP4 (observation | goal)."""
    video_fps: int = 20
    """Playback rate of the MP4s."""
    progress: bool = True
    """Show a progress bar."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """LMLS planner settings (the gripper threshold, step size and trunk tracing apply to every method)."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    """IBC's inference settings."""
    oracle_gripper: bool = False
    """Diagnostic: the scripted expert opens and closes the gripper, the controller only moves (isolates G)."""
    workers: int = 1
    """Processes running episodes in parallel, each with its own simulator (results equal the serial run's)."""
    executor: str = "servo"
    """How an action is executed: servo (drive the camera to its target pose, as a robot's position
    controller does) or command (one Meta-World step of displacement / 1 cm, which the hand's lag cuts short)."""
    substeps: int = 8
    """servo: at most this many simulator steps per action."""
    tolerance: float = 0.002
    """servo: stop early once the camera is this close to its target, metres."""
    gripper_steps: int = 0
    """Simulator steps the hand holds still while the gripper opens or closes, as a real gripper's blocking
    grasp (0: the gripper moves with the arm, Meta-World's default)."""
    trace: bool = False
    """Record every step in each episode's record (the controller's numbers, the commanded motion, the hand
    and object positions), to diagnose where episodes fail."""

    agreement: bool = False
    """Diagnostic: at every visited state, the angle (degrees) between the chosen motion and the task's scripted
    expert's and whether their gripper decisions match, per phase (approach, grasp, carry or turn, solved)."""

    held_out: bool = False
    """Diagnostic: also score the run's held-out demonstrations offline (the learned distance along each, whether
    it dips on the way, the planner's pick against the demonstrated action; lmls.evaluation.held_out)."""
    rerun: Path | None = None
    """Also write the rollouts as a Rerun recording (.rrd): each step's observation and camera, the goal, the
    chosen action, every candidate's predicted distance, G's gripper probability and the simulator's true
    distance to success (open it with `rerun FILE.rrd`)."""
    rerun_episodes: int = 5
    """--rerun: how many episodes to log, from the first (-1: all)."""
    oracle_distance: int = 0
    """Diagnostic: at every step, score this many of the checkpoint's candidates by executing each in the
    simulator and reading Meta-World's shaped reward, instead of by d and F (0: off; LMLS checkpoints)."""
    true_dynamics: int = 0
    """Diagnostic: at every step, score this many of the checkpoint's candidates by executing each in the
    simulator, rendering the image it reaches and reading the learned distance d of that image, instead of d of
    F's prediction; also records how F ranks the same candidates (0: off; LMLS checkpoints)."""

    def __post_init__(self) -> None:
        TASKS.get(self.task)
        self.split, self.goal, self.goal_offset = check_protocol(self.split, self.goal, self.goal_offset)
        if self.controller is not None:
            CONTROLLERS.get(self.controller)
        EXECUTORS.get(self.executor)
        if self.substeps < 1 or self.tolerance <= 0 or self.gripper_steps < 0:
            raise ConfigError(
                "substeps must be >= 1, tolerance > 0 and gripper_steps >= 0, got "
                f"{self.substeps}, {self.tolerance} and {self.gripper_steps}"
            )
        if self.oracle_distance < 0 or self.true_dynamics < 0:
            raise ConfigError(
                f"oracle_distance and true_dynamics must be >= 0 candidates, got {self.oracle_distance} and "
                f"{self.true_dynamics}"
            )
        if self.oracle_distance and self.true_dynamics:
            raise ConfigError("--oracle-distance and --true-dynamics each choose the executed candidate; use one")
        if self.episodes < 1 or self.max_steps < 1 or self.workers < 1:
            raise ConfigError(
                "episodes, max_steps and workers must be >= 1, got "
                f"{self.episodes}, {self.max_steps} and {self.workers}"
            )

    @property
    def base_seed(self) -> int:
        """The base seed of the split's starts."""
        return SPLIT_SEEDS[self.split]


def check_protocol(
    split: object, goal: object, goal_offset: tuple[float, float] = (1.0, 2.0)
) -> tuple[Split, GoalImage, tuple[float, float]]:
    """The evaluation protocol's options (lmls eval's, bench's, demo's) as their types; ConfigError naming the
    option that is out of range (and listing the valid names)."""
    if len(goal_offset) != 2 or not (0 <= goal_offset[0] <= 20 and 0 <= goal_offset[1] <= 45):
        raise ConfigError(f"goal_offset must be CM DEG within [0, 20] cm and [0, 45] degrees, got {goal_offset}")
    offset = (float(goal_offset[0]), float(goal_offset[1]))
    return choice(Split, split, "split"), choice(GoalImage, goal, "goal"), offset


def choice(kind: type[enum.Enum], value: object, name: str) -> Any:
    """`value` as a member of `kind`; a ConfigError listing the valid values otherwise."""
    try:
        return kind(value)
    except ValueError:
        valid = ", ".join(m.value for m in kind)
        raise ConfigError(f"{name} must be one of {valid}, got {value!r}") from None
