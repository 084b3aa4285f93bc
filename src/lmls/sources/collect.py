"""`lmls collect`: scripted-expert demonstrations from the simulated wrist camera.

Each attempt k resets the task to the configuration drawn from (seed, k) and runs
the expert until the task is solved (and the expert says it is finished, for experts
that end with a move of their own), then `settle_steps` more, so the last frame (the
goal image) shows the finished task. With `action_noise`, Gaussian noise is
added to the expert's motion command and the camera poses record the motion that
was actually executed; the gripper label stays the expert's command. With
`approach_offset`, any Meta-World expert demonstrates a correction: its approach aims
beside the object and it then recovers onto it (`lmls.envs.approach_offset`). With
`demonstrators="mixed"`, every episode is a human-like demonstrator's, drawn per episode
(`lmls.envs.human_like`): a style's pace, pauses, hesitations and tremor on the expert's
commands, and on Meta-World tasks an approach aimed beside the object; the expert's own
command is kept beside the executed one.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from lmls.config_io import config_record, config_to_dict
from lmls.data.episode import Episode
from lmls.data.video import EncoderStalled, VideoSettings
from lmls.data.writer import DatasetWriter
from lmls.envs.expert_run import SettleAfterSolved, noisy_command
from lmls.envs.human_like import Demonstrators, DemoStyle, HumanLike, check_demonstrations
from lmls.envs.metaworld_tasks import METAWORLD_V3, TASKS, SimTask, make_sim_task
from lmls.envs.sim_camera import SimCameraConfig
from lmls.envs.starts import SPLIT_SEEDS, episode_seed
from lmls.errors import ConfigError, SourceError

__all__ = ["CollectConfig", "CollectResult", "collect", "parallel_attempts", "record_attempt", "record_episode"]

log = logging.getLogger(__name__)

_TASK_HELP = (
    "Simulated task: "
    + ", ".join(name for name in TASKS.names() if not name.startswith("metaworld:"))
    + "; or any Meta-World v3 environment with its own scripted expert, as metaworld:NAME: "
    + ", ".join(METAWORLD_V3)
    + "."
)

CAMERA = "wrist"
"""Camera name in the dataset (feature observation.images.wrist)."""


@dataclass
class CollectConfig:
    """Record scripted-expert episodes of a simulated task from the wrist camera."""

    # What to record
    task: Annotated[str, tyro.conf.arg(help=_TASK_HELP)] = "push"
    episodes: int = 100
    """Number of episodes to keep."""
    out: Path = Path("runs/push")
    """Output dataset folder (LeRobot v3 layout)."""
    seed: int = 0
    """Base seed: attempt k uses the configuration and noise drawn from (seed, k); never 1000 or 2000, the base
    seeds of lmls eval's val and test starts."""
    # Demonstrations
    demonstrators: Demonstrators = "expert"
    """expert: the task's scripted experts as they are (one pace, no pauses, the same path from the same start).
    mixed: human-like demonstrators, one drawn per episode from three styles (brisk, careful, loose): the
    expert's commands at a mean pace of 45-100% with a slow sway, pauses (also to grasp), brief hesitations, a tremor
    that grows with the motion (up to 0.35 cm a step), and on Meta-World tasks an approach aimed up to 2.5 cm
    beside the object; the camera poses record what was executed. The step limit is doubled (unless
    --max-steps is given)."""
    action_noise: float = 0.0
    """Std of Gaussian noise added to the expert's xyz command, Meta-World units (1 = 1 cm per step)."""
    approach_offset: float = 0.0
    """Corrective demonstrations, cm (0: off): the expert aims its approach at a point up to this far from the
    object in the plane (drawn per episode), and once it has descended, or would close the gripper, it sees the
    true object and recovers onto it. Any Meta-World task; push-correct is push's own form (1.5 cm)."""
    max_steps: int | None = None
    """Steps before an attempt is cut off and counted as failed (None: the task's default)."""
    settle_steps: int = 5
    """Steps recorded after the task is first solved; the last frame is the goal image."""
    keep_failures: bool = False
    """Keep episodes that did not solve the task (they are discarded by default)."""
    max_attempts: int | None = None
    """Attempts before giving up on reaching `episodes` successes (None: 2 x episodes + 10)."""
    workers: int = 1
    """Processes that simulate and render episodes in parallel while this one encodes and writes them (1: all
    in this process); the dataset is the same for any number."""
    # Camera and storage
    camera: SimCameraConfig = field(default_factory=SimCameraConfig)
    """The simulated wrist camera."""
    video: VideoSettings = field(default_factory=VideoSettings)
    """Video encoding."""
    overwrite: bool = False
    """Replace the output folder if it exists."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        TASKS.get(self.task)
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")
        if self.action_noise < 0:
            raise ConfigError(f"action_noise must be >= 0, got {self.action_noise}")
        check_demonstrations(self.approach_offset, self.demonstrators)
        if self.approach_offset > 0 and TASKS.get(self.task).kind != "metaworld":
            raise ConfigError(
                f"approach_offset needs a Meta-World task (its observation holds the object's position); "
                f"{self.task} is a {TASKS.get(self.task).kind} task"
            )
        evaluation = {seed: split.value for split, seed in SPLIT_SEEDS.items()}
        if self.seed in evaluation:
            raise ConfigError(
                f"seed {self.seed} is the base seed of lmls eval's {evaluation[self.seed]} starts: demonstrations "
                "from it would train on the starts they are evaluated on; choose another --seed"
            )
        if self.max_steps is not None and self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.settle_steps < 0:
            raise ConfigError(f"settle_steps must be >= 0, got {self.settle_steps}")
        if self.workers < 1:
            raise ConfigError(f"workers must be >= 1, got {self.workers}")

    @property
    def attempts_allowed(self) -> int:
        return self.max_attempts if self.max_attempts is not None else 2 * self.episodes + 10


@dataclass
class CollectResult:
    """What `collect` did."""

    root: Path
    kept: int
    discarded: int
    frames: int
    seconds: float

    @property
    def frames_per_second(self) -> float:
        return self.frames / max(self.seconds, 1e-9)


def record_episode(
    task: SimTask,
    seed: int,
    max_steps: int,
    settle_steps: int,
    action_noise: float,
    noise_rng: np.random.Generator,
    demonstrator: HumanLike | None = None,
) -> Episode:
    """Runs the expert once from the configuration drawn from `seed`, its commands executed by `demonstrator`
    where one is given (else as they are); returns the episode."""
    step = task.reset(seed)
    images, poses, states = [step.image], [step.camera_pose], [step.state]
    rewards, successes, expert, executed = [], [], [], []
    end = SettleAfterSolved(task, settle_steps)
    for _ in range(max_steps):
        command = task.expert_action()
        action = command if demonstrator is None else demonstrator.command(command)
        action = noisy_command(action, action_noise, noise_rng)
        step = task.step(action)
        expert.append(command)
        executed.append(action)
        images.append(step.image)
        poses.append(step.camera_pose)
        states.append(step.state)
        rewards.append(step.reward)
        successes.append(step.success)
        if end.over(step):
            break
    final_command = task.expert_action()
    expert.append(final_command)
    executed.append(np.zeros_like(final_command))
    rewards.append(0.0)
    successes.append(successes[-1] if successes else False)
    length = len(images)
    done = np.zeros(length, bool)
    done[-1] = True
    expert_arr = np.stack(expert).astype(np.float32)
    return Episode(
        images={CAMERA: np.stack(images)},
        camera_poses=np.stack(poses),
        task=task.spec.description,
        gripper_labels=(expert_arr[:, 3] > 0).astype(np.int64),
        success=bool(step.success),
        extras={
            "observation.environment_state": np.stack(states).astype(np.float32),
            "expert_command": expert_arr,
            "executed_command": np.stack(executed).astype(np.float32),
            "next.reward": np.asarray(rewards, np.float32),
            "next.success": np.asarray(successes, bool),
            "next.done": done,
        },
        info={
            "name": f"{task.name}-seed{seed}",
            "seed": seed,
            "task": task.name,
            "env": task.spec.env_name,
            "solved_at_step": end.solved_at,
            "action_noise": action_noise,
        },
    )


ENCODER_TRIES = 3
"""Collections started over when the video encoder stalls (`EncoderStalled`): the episodes are drawn from their
seeds, so a new collection is the same dataset."""


def collect(config: CollectConfig) -> CollectResult:
    """Records `config.episodes` episodes and writes them as one dataset (started over from the first episode,
    up to ENCODER_TRIES times in all, if the video encoder stalls)."""
    start = time.perf_counter()
    for attempt in range(1, ENCODER_TRIES + 1):
        try:
            return _collect(config, start)
        except EncoderStalled as err:
            if attempt == ENCODER_TRIES:
                raise
            log.warning("%s; collecting again from the first episode (try %d of %d)", err, attempt + 1, ENCODER_TRIES)
    raise AssertionError("unreachable")


def _prepare_task(task: SimTask, config: CollectConfig) -> int:
    """Sets up `task`'s experts for `config` (corrective approaches); returns the attempts' step limit."""
    mixed = config.demonstrators == "mixed"
    if _offsets(task, config):
        task.offset_approach(config.approach_offset / 100.0)  # mixed: each episode's radius is its style's
    return config.max_steps or task.spec.max_steps * (2 if mixed else 1)


def _offsets(task: SimTask, config: CollectConfig) -> bool:
    return config.approach_offset > 0 or (config.demonstrators == "mixed" and task.spec.kind == "metaworld")


def record_attempt(task: SimTask, config: CollectConfig, attempt: int, expert_index: int, max_steps: int) -> Episode:
    """Attempt `attempt` of a collection, by the task's expert `expert_index` (mod the number of experts): the
    same episode in any process, as everything it draws comes from (config.seed, attempt)."""
    seed = episode_seed(config.seed, attempt)
    noise_rng = np.random.default_rng([config.seed, attempt, 1])
    expert = task.select_expert(expert_index)  # tasks with several experts alternate them by kept episode
    offsets = _offsets(task, config)
    demonstrator = None
    if config.demonstrators == "mixed":
        style_rng = np.random.default_rng([config.seed, attempt, 2])
        style = DemoStyle.draw(style_rng, approach=offsets)
        demonstrator = HumanLike(style, style_rng, task.expert_unit_m)
        if offsets:
            task.expert.radius = demonstrator.style.approach_cm / 100.0
    episode = record_episode(task, seed, max_steps, config.settle_steps, config.action_noise, noise_rng, demonstrator)
    episode.info["attempt"] = attempt
    episode.info["expert"] = expert
    if demonstrator is not None:
        episode.info["demonstrator"] = demonstrator.summary()
    if offsets:  # this episode's correction: how far off it aimed, when it recovered
        episode.info["approach_offset_m"] = task.expert.offset[:2].round(5).tolist()
        episode.info["approach_dropped_at_step"] = task.expert.dropped_at
    return episode


def _collect(config: CollectConfig, start: float) -> CollectResult:
    from tqdm import tqdm

    with make_sim_task(config.task, config.camera) as task:
        max_steps = _prepare_task(task, config)
        source = {
            "kind": task.spec.kind,
            "task": config.task,
            "env": task.spec.env_name,
            "camera": config_to_dict(config.camera),
            "expert": task.spec.policy,
            "expert_revision": task.spec.revision,  # which version of the experts made the demonstrations
        }
        if config.demonstrators == "mixed":  # only where it differs, so the experts' own datasets stay the same
            source["demonstrators"] = config.demonstrators
        writer = DatasetWriter(
            config.out,
            fps=task.fps,
            video=config.video,
            robot_type=task.spec.robot,
            overwrite=config.overwrite,
            source=source,
        )
        writer.attach_json("lmls_config.json", config_record("collect", config))
        kept = discarded = frames = 0
        bar = tqdm(total=config.episodes, desc=f"collect {config.task}", unit="ep", disable=not config.progress)
        if config.workers == 1:
            # lazily, one attempt at a time, each by the expert of the episodes kept so far (read when it runs)
            attempts = (
                record_attempt(task, config, attempt, kept, max_steps) for attempt in range(config.attempts_allowed)
            )
        else:
            attempts = parallel_attempts(config, len(task.experts), lambda: kept)
        with writer, bar, contextlib.closing(attempts):  # closed first: a pool's workers stop before the writer ends
            for episode in attempts:
                if episode.success or config.keep_failures:
                    writer.add_episode(episode)
                    kept += 1
                    frames += episode.length
                    bar.update(1)
                else:
                    discarded += 1
                bar.set_postfix(discarded=discarded)
                if kept == config.episodes:
                    break
            if kept < config.episodes:
                raise SourceError(
                    f"{config.task}: only {kept} of {config.episodes} episodes succeeded in "
                    f"{config.attempts_allowed} attempts ({discarded} discarded); lower --action-noise, "
                    "raise --max-steps or --max-attempts, or pass --keep-failures"
                )
    return CollectResult(Path(config.out), kept, discarded, frames, time.perf_counter() - start)


_WORKER: dict[str, object] = {}
"""A collection worker's own simulator, config and step limit (`parallel_attempts`)."""


def _start_worker(config: CollectConfig) -> None:
    os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's software renderer: one thread a worker, not every core
    task = make_sim_task(config.task, config.camera)
    _WORKER.update(task=task, config=config, max_steps=_prepare_task(task, config))


def _run_attempt(job: tuple[int, int]) -> Episode:
    attempt, expert_index = job
    return record_attempt(_WORKER["task"], _WORKER["config"], attempt, expert_index, _WORKER["max_steps"])


def parallel_attempts(config: CollectConfig, experts: int, kept: Callable[[], int]) -> Iterator[Episode]:
    """The attempts `collect` records, in attempt order, simulated and rendered by `config.workers` processes
    (`ordered_attempts` schedules them). `kept()` is the number of episodes kept so far."""
    import multiprocessing

    pool = multiprocessing.get_context("spawn").Pool(config.workers, initializer=_start_worker, initargs=(config,))
    try:
        submit = lambda attempt, expert: pool.apply_async(_run_attempt, ((attempt, expert),))  # noqa: E731
        yield from ordered_attempts(submit, experts, config.attempts_allowed, 2 * config.workers, kept)
    finally:
        pool.terminate()
        pool.join()


def ordered_attempts(
    submit: Callable[[int, int], Any], experts: int, attempts: int, window: int, kept: Callable[[], int]
) -> Iterator[Episode]:
    """Runs attempts ahead of the writer and yields their episodes in attempt order, as the serial loop would.

    `submit(attempt, expert)` starts an attempt and returns something whose get() gives its episode. Each is
    started with the expert it gets if every attempt before it is kept (kept episodes alternate the experts);
    where one was not, those queued behind it had the wrong expert and are started again."""
    queue: collections.deque = collections.deque()
    attempt = 0
    while attempt < attempts:
        while len(queue) < window and attempt + len(queue) < attempts:
            ahead, expert = attempt + len(queue), (kept() + len(queue)) % experts
            queue.append((expert, submit(ahead, expert)))
        expert, result = queue.popleft()
        if expert != kept() % experts:  # an attempt before it was not kept: the queue assumed the wrong experts
            queue.clear()
            continue
        yield result.get()
        attempt += 1
