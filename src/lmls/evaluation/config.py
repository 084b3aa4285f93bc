"""What `lmls eval` runs, torch-free (the CLI builds its help from it)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro

from lmls.control.config import PlannerConfig, PolicyConfig
from lmls.control.loading import CONTROLLERS
from lmls.envs.metaworld_tasks import TASKS
from lmls.errors import ConfigError
from lmls.evaluation.executors import EXECUTORS

__all__ = ["EvalConfig"]


@dataclass
class EvalConfig:
    """Evaluate a checkpoint closed-loop in the simulator from the wrist camera."""

    checkpoint: Annotated[Path, tyro.conf.Positional]
    """Checkpoint folder, or a run folder (its checkpoints/last)."""
    task: str = "push"
    """Simulated task to evaluate on."""
    episodes: int = 50
    """Evaluation episodes (starts)."""
    seed: int = 1000
    """Base seed of the evaluation starts (collect's default is 0, so they differ from training)."""
    max_steps: int = 300
    """Controller steps before an episode counts as failed."""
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

    def __post_init__(self) -> None:
        TASKS.get(self.task)
        if self.controller is not None:
            CONTROLLERS.get(self.controller)
        EXECUTORS.get(self.executor)
        if self.substeps < 1 or self.tolerance <= 0 or self.gripper_steps < 0:
            raise ConfigError(
                "substeps must be >= 1, tolerance > 0 and gripper_steps >= 0, got "
                f"{self.substeps}, {self.tolerance} and {self.gripper_steps}"
            )
        if self.episodes < 1 or self.max_steps < 1 or self.workers < 1:
            raise ConfigError(
                "episodes, max_steps and workers must be >= 1, got "
                f"{self.episodes}, {self.max_steps} and {self.workers}"
            )
