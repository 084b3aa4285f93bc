"""`lmls eval`: closed-loop rollouts of a controller in the simulator.

For every evaluation start (seed), a goal image is made from that start
(`lmls.evaluation.goal_images`: the scripted expert's own end view, an
independent noisy demonstration's, or a displaced photo of the end scene); the
task is then reset to the same start and the controller acts from the wrist
camera until it says it is done or `max_steps` pass. Its camera-frame actions
are executed by a servo that drives the camera to its target pose over up to
`substeps` simulator steps (`SimTask.move_camera`, what a robot's position
controller does), or, as an option, by one Meta-World command each
(`SimTask.command_for_motion`, which the hand's lag cuts to about half).

An episode records two outcomes: `success_any`, whether the task was solved at
any simulator step (Meta-World's flag, what most reports count), and
`success_end`, whether it is still solved at the episode's last step, when the
controller stopped or the steps ran out: the task done and left done. The
headline is `success_end`.

Starts come from the split's stream (`lmls.envs.starts`): val (base seed 1000)
to tune on, test (base seed 2000) to report on, both disjoint from collection's.
Writes eval_info.json (per-episode records, both success counts with 95% Wilson
intervals) and MP4s of the first few rollouts (observation | goal).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lmls import geometry
from lmls.atomic import written_whole
from lmls.config_io import config_record
from lmls.control.controller import Action, Controller
from lmls.control.loading import checkpoint_method, load_controller
from lmls.data.video import VideoEncoder, VideoSettings
from lmls.envs.metaworld_tasks import TASKS, SimTask, make_sim_task
from lmls.envs.sim_camera import SimCameraConfig
from lmls.envs.starts import episode_seed
from lmls.errors import LmlsError
from lmls.evaluation.agreement import StepAgreement, phase_of, step_agreement, summarise
from lmls.evaluation.config import EvalConfig
from lmls.evaluation.executors import EXECUTORS
from lmls.evaluation.goal_images import GoalImage, make_goal
from lmls.evaluation.oracle import FitOfF, fit_record, oracle_motion, summarise_fits, true_dynamics_motion
from lmls.evaluation.statistics import wilson_interval

__all__ = [
    "EvalResult",
    "Execution",
    "checkpoint_camera",
    "evaluate",
    "revision_mismatch",
    "run_episode",
]

log = logging.getLogger(__name__)


@dataclass
class EvalResult:
    """Aggregate of an evaluation."""

    out: Path
    successes: int
    """Episodes that ended with the task solved (success_end)."""
    successes_any: int
    """Episodes that solved the task at any step (success_any)."""
    episodes: int
    rate: float
    ci95: tuple[float, float]
    seconds: float
    controller: str
    held_out: dict | None = None
    """--held-out: the report on the run's held-out demonstrations (lmls.evaluation.held_out)."""


def checkpoint_camera(saved: dict) -> SimCameraConfig:
    """The camera the checkpoint's data was recorded with (from its saved config)."""
    source = saved["model"].get("source", {})
    camera = source.get("camera") if source.get("kind") in ("metaworld", "panda") else None
    shape = saved["model"]["image_shape"]
    if camera is None:
        return SimCameraConfig(image_size=int(shape[0]))
    return SimCameraConfig.from_record(camera)


def revision_mismatch(checkpoint: Path, source: dict, task: str) -> str | None:
    """Why the checkpoint's demonstrations may come from other experts than this evaluation's goal images, or None.

    Only a checkpoint trained on the evaluated task itself is compared. A dataset collected before
    `expert_revision` was recorded cannot say which experts made it: that is reported when the task has
    been revised since revision 0.
    """
    if source.get("task") != task:
        return None
    current = TASKS.get(task).revision
    fix = f"collect the data again (lmls collect --task {task}) and retrain to compare like with like"
    if "expert_revision" not in source:
        if current == 0:
            return None
        return (
            f"{checkpoint}: its {task} dataset does not record which revision of the experts made it (collected "
            f"before lmls recorded that), and the goal images come from revision {current}; if the data is older "
            f"than that revision, {fix}"
        )
    trained = int(source["expert_revision"])
    if trained == current:
        return None
    return (
        f"{checkpoint}: trained on {task} demonstrations of expert revision {trained}, but the goal images now "
        f"come from revision {current}; {fix}"
    )


def _default_out(checkpoint: Path, config: EvalConfig) -> Path:
    """<run>/eval-<task>-<controller>, with the checkpoint's name unless it is checkpoints/last or the run."""
    name = f"eval-{config.task}-{config.controller}"
    if checkpoint.parent.name != "checkpoints":
        return checkpoint / name
    if checkpoint.name == "last":
        return checkpoint.parent.parent / name
    return checkpoint.parent.parent / f"{name}-{checkpoint.name}"


@dataclass(frozen=True)
class Execution:
    """How a controller's actions reach the simulated arm."""

    executor: str = "servo"
    """servo (drive the camera to its target pose) or command (one Meta-World step per action)."""
    substeps: int = 8
    """servo: at most this many simulator steps per action."""
    tolerance: float = 0.002
    """servo: stop early once the camera is this close to its target, metres."""
    gripper_steps: int = 0
    """Simulator steps the hand holds still while the gripper changes state (0: move and grip at once)."""
    oracle_gripper: bool = False
    """Diagnostic: the scripted expert decides the gripper."""
    trace: bool = False
    """Record every step (the controller's numbers, the motion, the hand and object positions)."""
    agreement: bool = False
    """Diagnostic: compare every step's choice with the task's scripted expert's (lmls.evaluation.agreement)."""
    oracle_distance: int = 0
    """Diagnostic: score this many candidates a step in the simulator instead of by d and F (lmls.evaluation.oracle;
    0: off)."""
    true_dynamics: int = 0
    """Diagnostic: score this many candidates a step by d of the image each really reaches, instead of by F's
    prediction (lmls.evaluation.oracle; 0: off)."""


_ORACLE_STREAM = 91
"""Seeds the oracle's candidate draws apart from every other stream of an episode."""


def run_episode(
    task: SimTask,
    controller: Controller,
    seed: int,
    max_steps: int,
    frames: list[np.ndarray] | None = None,
    execution: Execution | None = None,
    goal_kind: GoalImage = GoalImage.REPLICA,
    goal_offset: tuple[float, float] = (1.0, 2.0),
    view: dict | None = None,
) -> dict[str, object]:
    """One closed-loop episode from the start drawn from `seed`; returns its record. With `view` (a dict), also
    fills view["goal"] and view["steps"] (each step's image, camera pose, motion, gripper command, the
    controller's info and the simulator's numbers after it) for `lmls.evaluation.rerun_rollouts`."""
    execution = execution or Execution()
    execute = EXECUTORS.get(execution.executor)
    made = make_goal(task, seed, goal_kind, goal_offset)
    goal = made.image
    if view is not None:
        view["goal"], view["steps"] = goal, []
    step = task.reset(seed)
    controller.reset(seed)
    success, steps, distance, done, sim_steps = False, 0, float("nan"), False, 0
    object_x = [float(step.state[4])]  # Meta-World's object x: which way round an obstacle it went
    closed = False  # the gripper is open after a reset
    solved_at: int | None = None
    trace: list[dict[str, object]] = []
    # per controller step: d(i_t, i_g) of the image it acted on, and whether that state solves the task; the
    # episode any stop test would have run is this one cut where the test fires (lmls.evaluation.stop_rule)
    distances: list[float | None] = []
    solved: list[bool] = []
    started = time.perf_counter()
    agreement: list[StepAgreement] = []
    oracle_rng = np.random.default_rng([seed % 2**32, _ORACLE_STREAM])
    rewards: list[float] = []  # Meta-World's dense reward of the state each controller step ends in
    fits: list[tuple[str, FitOfF]] = []  # --true-dynamics: each step's phase, how F ranked its executed candidates
    for steps in range(1, max_steps + 1):  # steps is the episode length afterwards
        expert = task.expert_action() if execution.oracle_gripper or execution.agreement else None
        action = controller.act(step.image, goal)
        distance = float(action.info.get("distance", float("nan")))
        distances.append(distance if np.isfinite(distance) else None)
        solved.append(bool(step.success))
        if frames is not None:
            frames.append(np.concatenate([step.image, goal], axis=1))
        if action.done:
            done = True
            break
        phase = ""
        if execution.agreement or execution.true_dynamics:
            own = task.spec.phase(step.state) if task.spec.phase is not None else None
            phase = phase_of(step.info, bool(step.success), own)
        close = bool(expert[3] > 0) if execution.oracle_gripper else action.gripper_close
        if execution.gripper_steps and bool(close) != closed:  # a blocking grasp or release, hand held still
            step, simulated = task.actuate_gripper(bool(close), execution.gripper_steps)
            sim_steps += simulated
        closed = bool(close)
        if execution.oracle_distance:  # the candidates scored by the simulator's reward instead of d and F

            def candidate(motion: np.ndarray, close: bool | None = close) -> tuple:
                return execute(task, motion, close, execution.substeps, execution.tolerance, render=False)

            motion, _ = oracle_motion(task, controller, close, execution.oracle_distance, oracle_rng, candidate)
            action = dataclasses.replace(action, motion=motion)
        elif execution.true_dynamics:  # the candidates scored by d of the images they really reach, not by F

            def rendered(motion: np.ndarray, close: bool | None = close) -> tuple:
                return execute(task, motion, close, execution.substeps, execution.tolerance)

            count = execution.true_dynamics
            predicted = action.info.get("candidate_distances")  # F's, for every candidate (report_candidates)
            motion, _, fit = true_dynamics_motion(task, controller, predicted, goal, count, oracle_rng, rendered)
            fits.append((phase, fit))
            action = dataclasses.replace(action, motion=motion)
        if execution.agreement:
            camera = task.camera_pose()
            agreement.append(
                step_agreement(camera, action.motion, action.gripper_close, expert, task.expert_unit_m, phase)
            )
        before, seen, pose = step.state, step.image, task.camera_pose()
        step, simulated = execute(task, action.motion, close, execution.substeps, execution.tolerance)
        sim_steps += simulated
        rewards.append(float(step.reward))
        if view is not None:
            numbers = {k: float(v) for k, v in step.info.items() if isinstance(v, int | float | np.floating)}
            view["steps"].append(
                {
                    "image": seen,
                    "pose": pose,
                    "motion": action.motion,
                    "gripper_close": close,
                    "info": action.info,
                    "sim": {**numbers, "reward": float(step.reward), "success": float(step.success)},
                }
            )
        if execution.trace:
            trace.append(_trace_step(steps, action, bool(close), before, step.state, rewards[-1]))
        object_x.append(float(step.state[4]))
        success = success or step.success_any
        solved_at = solved_at or (steps if step.success_any else None)
    if frames is not None:
        frames.append(np.concatenate([step.image, goal], axis=1))
    return {
        "seed": seed,
        "success_end": bool(step.success),  # the state the episode ended in
        "success_any": bool(success),
        "first_success_step": solved_at,
        "steps": steps,
        "sim_steps": sim_steps,
        "final_distance": distance,
        "sum_reward": float(sum(rewards)),
        "max_reward": max(rewards, default=0.0),
        "stopped_by_controller": done,
        "distance_trace": distances,
        "solved_trace": solved,
        "expert_solved": made.solved,
        **made.record(),
        "expert": task.expert_name,
        "object_x_range": [min(object_x), max(object_x)],
        "final_info": {k: float(v) for k, v in step.info.items() if isinstance(v, int | float | np.floating)},
        "seconds": time.perf_counter() - started,
        **({"trace": trace} if execution.trace else {}),
        **({"agreement": [list(a) for a in agreement]} if execution.agreement else {}),
        **({"true_dynamics": [fit_record(phase, fit) for phase, fit in fits]} if execution.true_dynamics else {}),
    }


def _trace_step(
    index: int, action: Action, close: bool, before: np.ndarray, after: np.ndarray, reward: float
) -> dict[str, object]:
    """One step of an episode's trace: what the controller reported and did, and where hand and object went."""
    numbers = {k: float(v) for k, v in action.info.items() if isinstance(v, int | float | np.floating)}
    return {
        "step": index,
        **numbers,
        "gripper_close": close,
        "motion_m": [round(float(v), 5) for v in geometry.translations(action.motion)],
        "hand_before": [round(float(v), 4) for v in before[:3]],  # Meta-World's state: hand xyz first,
        "hand_after": [round(float(v), 4) for v in after[:3]],
        "object_after": [round(float(v), 4) for v in after[4:7]],  # then the gripper opening, then the object
        "reward": reward,  # Meta-World's dense reward of the state the step ended in
    }


_WORKER: dict[str, object] = {}
RERUN_PARTS = ".rerun-episodes"
"""Where the evaluation's workers write their episodes' Rerun views before they are joined into --rerun."""
RERUN_ID = "lmls-eval"
"""The recording id of an evaluation's Rerun view (every episode's file carries it, so they join into one)."""


def _start_worker(config: EvalConfig, camera: SimCameraConfig, out: Path, threads: int | None) -> None:
    """Builds this process's controller and simulator (once per worker). A pool restarts a worker whose
    initializer raises, forever, so an error (a checkpoint that does not load) is kept for its first job to raise."""
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    _WORKER["config"], _WORKER["out"], _WORKER["camera"] = config, out, camera
    try:
        _WORKER["controller"] = load_controller(
            Path(config.checkpoint), config.controller, config.planner, config.policy, config.base_seed
        )
        _WORKER["task"] = make_sim_task(config.task, camera)
    except LmlsError as err:
        _WORKER["error"] = err


def _close_worker() -> None:
    """Closes this process's simulator and lets go of its controller."""
    task = _WORKER.pop("task", None)  # none when the controller did not load
    if task is not None:
        task.close()  # type: ignore[attr-defined]
    _WORKER.clear()


def _run_job(k: int) -> dict[str, object]:
    """Episode k of the evaluation, in whichever process runs it."""
    if "error" in _WORKER:
        raise _WORKER["error"]  # type: ignore[misc]  # pickled back to the parent, which says it in one line
    config, out = _WORKER["config"], _WORKER["out"]
    assert isinstance(config, EvalConfig) and isinstance(out, Path)
    frames: list[np.ndarray] | None = [] if k < config.videos else None
    seed = episode_seed(config.base_seed, k)
    _WORKER["task"].select_expert(k)  # type: ignore[union-attr]  # the goal's expert, in turn as in collect
    execution = Execution(
        config.executor,
        config.substeps,
        config.tolerance,
        config.gripper_steps,
        config.oracle_gripper,
        config.trace,
        config.agreement,
        config.oracle_distance,
        config.true_dynamics,
    )
    controller = _WORKER["controller"]
    view = {} if config.rerun is not None and (config.rerun_episodes < 0 or k < config.rerun_episodes) else None
    if hasattr(controller, "report_candidates"):  # every candidate's predicted distance, for a view or --true-dynamics
        controller.report_candidates = view is not None or config.true_dynamics > 0
    record = run_episode(
        _WORKER["task"],
        controller,
        seed,
        config.max_steps,
        frames,
        execution,
        config.goal,
        config.goal_offset,
        view,
    )
    record["episode"] = k
    if frames:
        _write_video(out / f"rollout-{k:03d}.mp4", frames, config.video_fps)
    if view is not None:
        from lmls.evaluation.rerun_rollouts import candidate_points, log_rollout

        camera = _WORKER["camera"]
        assert isinstance(camera, SimCameraConfig)
        parts = out / RERUN_PARTS
        parts.mkdir(exist_ok=True)
        points = candidate_points(controller)
        log_rollout(
            parts / f"episode-{k:03d}.rrd",
            RERUN_ID,
            k,
            config.episodes,
            view["steps"],
            view["goal"],
            camera.fov,
            points,
        )
    return record


def evaluate(config: EvalConfig) -> EvalResult:
    """Runs `lmls eval`: writes config.out (default <run>/eval-<task>-<controller>) whole, or nothing."""
    from lmls.models.checkpoint import checkpoint_digest, load_checkpoint_config

    checkpoint = Path(config.checkpoint)
    if config.rerun is not None:
        from lmls.data.rerun_views import check_rerun

        check_rerun()
    config = dataclasses.replace(config, controller=config.controller or checkpoint_method(checkpoint))
    out = config.out or _default_out(checkpoint, config)
    saved = load_checkpoint_config(checkpoint)  # the controller has the weights; only the config is needed
    camera = checkpoint_camera(saved)
    mismatch = revision_mismatch(checkpoint, saved["model"].get("source", {}), config.task)
    if mismatch:
        log.warning("%s", mismatch)
    out.parent.mkdir(parents=True, exist_ok=True)
    digest = checkpoint_digest(checkpoint)  # read before the episodes: the weights they run
    with written_whole(out) as staged:  # a failed or interrupted evaluation leaves no folder (or the old one)
        summary = _run_episodes(config, camera, staged, mismatch, out)
        summary["checkpoint_digest"] = digest
        if config.held_out:
            from lmls.evaluation.held_out import held_out_report

            summary["held_out"] = held_out_report(checkpoint)
        if config.rerun is not None:  # the episodes' views, one file each, joined into one recording
            from lmls.evaluation.rerun_rollouts import merge

            merge(sorted((staged / RERUN_PARTS).glob("episode-*.rrd")), config.rerun, RERUN_ID)
            shutil.rmtree(staged / RERUN_PARTS)
            summary["rerun"] = str(config.rerun)
        (staged / "eval_info.json").write_text(json.dumps(summary, indent=2) + "\n")
    return EvalResult(
        out,
        summary["successes"],
        summary["successes_any"],
        summary["episodes"],
        summary["success_rate"],
        tuple(summary["ci95"]),
        summary["seconds"],
        config.controller,
        summary.get("held_out"),
    )


def _run_episodes(config: EvalConfig, camera: SimCameraConfig, out: Path, mismatch: str | None, final: Path) -> dict:
    """Runs the evaluation's episodes (videos into `out`, the folder that becomes `final`) and returns
    eval_info.json's contents."""
    import multiprocessing
    import os

    from tqdm import tqdm

    records: list[dict[str, object]] = []
    started = time.perf_counter()
    jobs = range(config.episodes)
    workers = min(config.workers, config.episodes)  # a process with no episode to run would only cost its start
    # the controller and simulator are built here first, so a checkpoint that does not load is refused at once
    _start_worker(config, camera, out, None)
    if "error" in _WORKER or workers > 1:  # the pool's workers build their own
        error = _WORKER.get("error")
        _close_worker()
        if error is not None:
            raise error
    bar = tqdm(
        total=config.episodes,
        desc=f"eval {config.task} ({config.controller})",
        unit="ep",
        disable=not config.progress,
    )
    if workers == 1:
        results = map(_run_job, jobs)
        pool = None
    else:  # each worker owns a simulator and a controller; episodes are independent of their order
        usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        threads = max(1, usable // workers)  # the cores this process may run on (taskset, a container's cpuset)
        pool = multiprocessing.get_context("spawn").Pool(
            workers, initializer=_start_worker, initargs=(config, camera, out, threads)
        )
        results = pool.imap_unordered(_run_job, jobs)
    try:
        for record in results:
            records.append(record)
            bar.update(1)
            bar.set_postfix(success=f"{sum(r['success_end'] for r in records)}/{len(records)}")
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
        else:
            _close_worker()  # the serial run's controller is not kept alive after it
    records.sort(key=lambda r: int(r["episode"]))
    successes = sum(r["success_end"] for r in records)
    successes_any = sum(r["success_any"] for r in records)
    low, high = wilson_interval(successes, len(records))
    fallbacks = [r["episode"] for r in records if "goal_fallback" in r]
    if fallbacks:
        log.warning(
            "%s: %d of %d goals are not %s goals (%s); each record's goal_fallback says why",
            out,
            len(fallbacks),
            len(records),
            config.goal.value,
            records[fallbacks[0]]["goal_fallback"],
        )
    summary = {
        **config_record("eval", config),
        "task": config.task,
        "controller": config.controller,
        "task_revision": TASKS.get(config.task).revision,  # the experts that made the goal images
        "revision_mismatch": mismatch,
        "split": config.split.value,
        "goal": config.goal.value,
        "goal_offset": list(config.goal_offset),
        "goal_fallbacks": len(fallbacks),
        "goal_camera_offset_cm": _mean(records, "goal_camera_offset_cm"),
        "goal_camera_offset_deg": _mean(records, "goal_camera_offset_deg"),
        "oracle_gripper": config.oracle_gripper,
        "oracle_distance": config.oracle_distance,
        "true_dynamics": config.true_dynamics,
        **(
            {"true_dynamics_fit": summarise_fits([r["true_dynamics"] for r in records])} if config.true_dynamics else {}
        ),
        **({"agreement": summarise([r["agreement"] for r in records])} if config.agreement else {}),
        "executor": config.executor,
        "gripper_steps": config.gripper_steps,
        "episodes": len(records),
        "success_rule": "success_end: solved at the episode's last step (success_any: at any simulator step)",
        "successes": successes,
        "success_rate": successes / len(records),
        "ci95": [low, high],
        "successes_any": successes_any,
        "success_rate_any": successes_any / len(records),
        "ci95_any": list(wilson_interval(successes_any, len(records))),
        "ci_method": "Wilson score, 95% (scipy.stats.binomtest)",
        "seeds": {
            "split": config.split.value,
            "base_seed": config.base_seed,
            "episode_seed": "SeedSequence([base_seed, k])",
        },
        "mean_steps": float(np.mean([r["steps"] for r in records])),
        "mean_sim_steps": float(np.mean([r["sim_steps"] for r in records])),
        "expert_solved": int(sum(r["expert_solved"] for r in records)),
        "seconds": time.perf_counter() - started,
        **lerobot_keys(records, time.perf_counter() - started, sorted(out.glob("rollout-*.mp4")), final),
        "records": records,
    }
    return summary


def lerobot_keys(records: list[dict], seconds: float, videos: list[Path], out: Path) -> dict[str, object]:
    """eval_info.json's keys in LeRobot's shape (`lerobot-eval`'s per_episode, aggregated and video_paths), so
    scripts written for LeRobot read an lmls evaluation unchanged. Their `success` is LeRobot's: solved at some
    step of the episode (lmls's success_any); lmls's headline, success_end, is `successes`. `videos` are the
    rollout videos, listed under the evaluation's folder `out`."""
    n = len(records)
    solved = [bool(r["success_any"]) for r in records]
    low, high = wilson_interval(sum(solved), n)
    return {
        "per_episode": [
            {
                "episode_ix": int(r["episode"]),
                "sum_reward": r["sum_reward"],
                "max_reward": r["max_reward"],
                "success": bool(r["success_any"]),
                "seed": int(r["seed"]),
            }
            for r in records
        ],
        "aggregated": {
            "avg_sum_reward": float(np.mean([r["sum_reward"] for r in records])),
            "avg_max_reward": float(np.mean([r["max_reward"] for r in records])),
            "pc_success": 100.0 * sum(solved) / n,
            "n_episodes": n,
            "n_success": sum(solved),
            "pc_success_ci95": [100.0 * low, 100.0 * high],
            "eval_s": seconds,
            "eval_ep_s": seconds / n,
        },
        "video_paths": [str(out / video.name) for video in videos],
    }


def _mean(records: list[dict[str, object]], key: str) -> float:
    return float(np.mean([float(r[key]) for r in records]))  # type: ignore[arg-type]


def _write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    height, width = frames[0].shape[:2]
    if height % 2 or width % 2:
        raise LmlsError(f"{path}: rollout frames must have even sizes, got {width}x{height}")
    with VideoEncoder(path, fps, width, height, VideoSettings(codec="libx264", crf=23)) as encoder:
        for frame in frames:
            encoder.write(frame)
