"""`lmls eval`: closed-loop rollouts of a controller in the simulator.

For every evaluation start (seed), the scripted expert is run from that start
without rendering to produce the goal image (its final wrist view); the task is
then reset to the same start and the controller acts from the wrist camera until
it stops, the task is solved, or `max_steps` pass. Its camera-frame actions
become Meta-World commands (`SimTask.command_for_motion`). Starts are drawn from
`seed` (default 1000) exactly as `collect` draws them from its seed (default 0),
so evaluation starts are not training starts.

Writes eval_info.json (per-episode records and the success rate with a 95%
Wilson interval) and MP4s of the first few rollouts (observation | goal).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from lmls.config_io import config_record
from lmls.control.controller import Controller
from lmls.control.lmls_planner import LMLSController, PlannerConfig
from lmls.control.random_actions import RandomController
from lmls.data.video import VideoEncoder, VideoSettings
from lmls.errors import ConfigError, LmlsError
from lmls.evaluation.statistics import wilson_interval
from lmls.registry import Registry
from lmls.sources.collect import episode_seed
from lmls.sources.metaworld_tasks import TASKS, SimTask
from lmls.sources.sim_camera import SimCameraConfig

__all__ = ["CONTROLLERS", "EvalConfig", "EvalResult", "evaluate", "run_episode"]

CONTROLLERS: Registry[Callable[[Path, PlannerConfig, int], Controller]] = Registry("controller")
CONTROLLERS.add("lmls", lambda path, planner, seed: LMLSController.from_pretrained(path, planner))
CONTROLLERS.add("random", lambda path, planner, seed: RandomController.from_pretrained(path, seed))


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
    controller: str = "lmls"
    """Controller: lmls (the planner) or random (random training actions)."""
    out: Path | None = None
    """Output folder (default: <run>/eval-<task>-<controller>)."""
    videos: int = 3
    """Episodes to save as MP4 (observation | goal)."""
    video_fps: int = 20
    """Playback rate of the MP4s."""
    progress: bool = True
    """Show a progress bar."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """LMLS planner settings."""
    oracle_gripper: bool = False
    """Diagnostic: the scripted expert opens and closes the gripper, the controller only moves (isolates G)."""

    def __post_init__(self) -> None:
        TASKS.get(self.task)
        CONTROLLERS.get(self.controller)
        if self.episodes < 1 or self.max_steps < 1:
            raise ConfigError("episodes and max_steps must be >= 1")


@dataclass
class EvalResult:
    """Aggregate of an evaluation."""

    out: Path
    successes: int
    episodes: int
    rate: float
    ci95: tuple[float, float]
    seconds: float


def _camera_for(checkpoint: Path) -> SimCameraConfig:
    from lmls.training.checkpoint import load_checkpoint_config

    saved = load_checkpoint_config(checkpoint)  # the controller has the weights; only the config is needed
    source = saved["model"].get("source", {})
    camera = source.get("camera") if source.get("kind") == "metaworld" else None
    shape = saved["model"]["image_shape"]
    if camera is None:
        return SimCameraConfig(image_size=int(shape[0]))
    return SimCameraConfig(
        image_size=int(camera["image_size"]),
        fov=float(camera["fov"]),
        mount_offset=tuple(camera["mount_offset"]),
        table_texture=camera["table_texture"],
        shadows=bool(camera["shadows"]),
    )


def _default_out(checkpoint: Path, config: EvalConfig) -> Path:
    """<run>/eval-<task>-<controller>, with the checkpoint's name unless it is checkpoints/last or the run."""
    name = f"eval-{config.task}-{config.controller}"
    if checkpoint.parent.name != "checkpoints":
        return checkpoint / name
    if checkpoint.name == "last":
        return checkpoint.parent.parent / name
    return checkpoint.parent.parent / f"{name}-{checkpoint.name}"


def run_episode(
    task: SimTask,
    controller: Controller,
    seed: int,
    max_steps: int,
    frames: list[np.ndarray] | None = None,
    oracle_gripper: bool = False,
) -> dict[str, object]:
    """One closed-loop episode from the start drawn from `seed`; returns its record."""
    goal, expert_solved = task.expert_goal(seed, task.spec.max_steps)
    step = task.reset(seed)
    controller.reset()
    success, steps, distance, done = False, 0, float("nan"), False
    started = time.perf_counter()
    for steps in range(1, max_steps + 1):  # noqa: B007 - steps is the episode length afterwards
        action = controller.act(step.image, goal)
        distance = float(action.info.get("distance", float("nan")))
        if frames is not None:
            frames.append(np.concatenate([step.image, goal], axis=1))
        if action.done:
            done = True
            break
        close = bool(task.expert_action()[3] > 0) if oracle_gripper else action.gripper_close
        step = task.step(task.command_for_motion(action.motion, close))
        success = success or step.success
        if success:
            break
    if frames is not None:
        frames.append(np.concatenate([step.image, goal], axis=1))
    return {
        "seed": seed,
        "success": bool(success),
        "steps": steps,
        "final_distance": distance,
        "stopped_by_controller": done,
        "expert_solved": expert_solved,
        "seconds": time.perf_counter() - started,
    }


def evaluate(config: EvalConfig) -> EvalResult:
    from tqdm import tqdm

    checkpoint = Path(config.checkpoint)
    controller = CONTROLLERS.get(config.controller)(checkpoint, config.planner, config.seed)
    out = config.out or _default_out(checkpoint, config)
    out.mkdir(parents=True, exist_ok=True)
    camera = _camera_for(checkpoint)
    records = []
    started = time.perf_counter()
    with SimTask(config.task, camera) as task:
        bar = tqdm(
            range(config.episodes),
            desc=f"eval {config.task} ({config.controller})",
            unit="ep",
            disable=not config.progress,
        )
        for k in bar:
            frames: list[np.ndarray] | None = [] if k < config.videos else None
            seed = episode_seed(config.seed, k)
            record = run_episode(task, controller, seed, config.max_steps, frames, config.oracle_gripper)
            record["episode"] = k
            records.append(record)
            if frames:
                _write_video(out / f"rollout-{k:03d}.mp4", frames, config.video_fps)
            bar.set_postfix(success=f"{sum(r['success'] for r in records)}/{len(records)}")
    successes = sum(r["success"] for r in records)
    low, high = wilson_interval(successes, len(records))
    summary = {
        **config_record("eval", config),
        "task": config.task,
        "controller": config.controller,
        "oracle_gripper": config.oracle_gripper,
        "episodes": len(records),
        "successes": successes,
        "success_rate": successes / len(records),
        "ci95": [low, high],
        "ci_method": "Wilson score, 95%",
        "seeds": {"base_seed": config.seed, "episode_seed": "SeedSequence([base_seed, k])"},
        "mean_steps": float(np.mean([r["steps"] for r in records])),
        "expert_solved": int(sum(r["expert_solved"] for r in records)),
        "seconds": time.perf_counter() - started,
        "records": records,
    }
    (out / "eval_info.json").write_text(json.dumps(summary, indent=2) + "\n")
    return EvalResult(out, successes, len(records), successes / len(records), (low, high), summary["seconds"])


def _write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    height, width = frames[0].shape[:2]
    if height % 2 or width % 2:
        raise LmlsError(f"{path}: rollout frames must have even sizes, got {width}x{height}")
    with VideoEncoder(path, fps, width, height, VideoSettings(codec="libx264", crf=23)) as encoder:
        for frame in frames:
            encoder.write(frame)
