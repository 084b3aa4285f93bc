"""The evaluation protocol: disjoint start streams, goal images a user could take, success at the end, and
intervals that respect seed-to-seed spread."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lmls import geometry
from lmls.control.controller import Action
from lmls.envs.expert_run import expert_finished
from lmls.envs.metaworld_tasks import TASKS, SimTask, make_sim_task
from lmls.envs.sim_camera import SimCameraConfig
from lmls.envs.starts import SPLIT_SEEDS, Split, episode_seed
from lmls.errors import ConfigError
from lmls.evaluation.bench import BenchConfig, _aggregate, migrate
from lmls.evaluation.bench_compare import compare_runs
from lmls.evaluation.bench_folder import PROTOCOL_VERSION
from lmls.evaluation.config import EvalConfig
from lmls.evaluation.goal_images import GoalImage, make_goal
from lmls.evaluation.rollout import Execution, run_episode
from lmls.evaluation.statistics import paired_difference, seed_interval, verdict, wilson_interval
from lmls.sources.collect import CollectConfig

# --- starts ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["push", pytest.param("pick-place", marks=pytest.mark.slow)])
def test_collection_val_and_test_never_share_a_metaworld_start(name: str) -> None:
    """The object and goal positions Meta-World draws for 200 collection attempts and 50 starts of each split
    (a bench cell's) are all distinct across the three streams (and the seeds are too)."""
    streams = {"collection": (0, 200), "val": (SPLIT_SEEDS[Split.VAL], 50), "test": (SPLIT_SEEDS[Split.TEST], 50)}
    starts: dict[str, set[tuple]] = {}
    seeds: dict[str, set[int]] = {}
    with SimTask(name, SimCameraConfig(image_size=16)) as task:
        for stream, (base, count) in streams.items():
            seeds[stream] = {episode_seed(base, k) for k in range(count)}
            starts[stream] = set()
            for seed in seeds[stream]:
                state = task.reset(seed).state
                starts[stream].add(tuple(np.round(np.r_[state[4:7], state[-3:]], 6)))  # object xyz, goal xyz
    for a, b in [("collection", "val"), ("collection", "test"), ("val", "test")]:
        assert not seeds[a] & seeds[b], (a, b)
        assert not starts[a] & starts[b], (a, b)
    assert len(starts["val"]) > 45 and len(starts["test"]) > 45  # the streams really are random starts


def test_collection_refuses_the_evaluation_seeds() -> None:
    for split, seed in SPLIT_SEEDS.items():
        with pytest.raises(ConfigError, match=f"seed {seed} is the base seed of lmls eval's {split.value} starts"):
            CollectConfig(task="push", out=Path("unused"), seed=seed)


def test_unknown_split_or_goal_lists_the_valid_ones(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="split must be one of val, test, got 'train'"):
        EvalConfig(checkpoint=tmp_path, split="train")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="goal must be one of replica, independent, perturbed, got 'photo'"):
        EvalConfig(checkpoint=tmp_path, goal="photo")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="goal_offset must be CM DEG"):
        EvalConfig(checkpoint=tmp_path, goal_offset=(-1.0, 2.0))
    with pytest.raises(ConfigError, match="goal_offset must be CM DEG"):  # the bench says so before it trains
        BenchConfig("smoke", goal_offset=(30.0, 2.0))
    with pytest.raises(ConfigError, match="split must be one of val, test"):
        BenchConfig("smoke", split="train")  # type: ignore[arg-type]
    assert EvalConfig(checkpoint=tmp_path).base_seed == 1000
    assert EvalConfig(checkpoint=tmp_path, split="test").base_seed == 2000  # type: ignore[arg-type]
    for argv in (["--split", "train"], ["--goal", "photo"]):  # the command line says the same, in one line
        done = subprocess.run(
            [sys.executable, "-m", "lmls", "eval", str(tmp_path), *argv], capture_output=True, text=True, check=False
        )
        assert done.returncode != 0 and "Traceback" not in done.stderr
        assert ("val" in done.stderr and "test" in done.stderr) or ("replica" in done.stderr), done.stderr


# --- goal images --------------------------------------------------------------------------------------------


def test_goal_images_replica_independent_and_perturbed() -> None:
    seed = episode_seed(1000, 0)
    with SimTask("push-correct", SimCameraConfig(image_size=64, tilt=15.0)) as task:
        replica = make_goal(task, seed, GoalImage.REPLICA, (1.0, 2.0))
        expert_image, solved = task.expert_goal(seed, task.spec.max_steps)
        assert np.array_equal(replica.image, expert_image) and replica.solved == solved
        assert replica.camera_offset_cm == 0.0 and "goal_fallback" not in replica.record()
        independent = make_goal(task, seed, GoalImage.INDEPENDENT, (1.0, 2.0))
        assert independent.kind is GoalImage.INDEPENDENT and independent.solved and independent.fallback is None
        assert 0.0 < independent.camera_offset_cm < 10.0 and not np.array_equal(independent.image, replica.image)
        assert independent.camera_offset_deg < 1e-3  # Meta-World's hand never rotates
        again = make_goal(task, seed, GoalImage.INDEPENDENT, (1.0, 2.0))
        assert np.array_equal(again.image, independent.image)  # its noise comes from the start's own stream
        still = make_goal(task, seed, GoalImage.PERTURBED, (0.0, 0.0))
        assert np.array_equal(still.image, replica.image)  # no offset: the replica, pixel for pixel
        pose = task.camera_pose()
        moved = make_goal(task, seed, GoalImage.PERTURBED, (2.0, 4.0))
        assert not np.array_equal(moved.image, replica.image) and moved.record()["goal_camera_offset_cm"] == 2.0
        np.testing.assert_allclose(task.camera_pose(), pose)  # the photo moved the camera, not the scene


def test_a_displaced_render_sees_from_the_displaced_pose() -> None:
    """Moving the camera 3 cm along its own x shifts the view: the image equals neither the original nor itself
    moved the other way, and zero motion renders the original exactly."""
    with SimTask("push", SimCameraConfig(image_size=64)) as task:
        task.reset(3)
        plain = task.render()
        assert np.array_equal(task.render_displaced(np.eye(4)), plain)
        right = task.render_displaced(geometry.make_transform(np.eye(3), np.array([0.03, 0.0, 0.0])))
        left = task.render_displaced(geometry.make_transform(np.eye(3), np.array([-0.03, 0.0, 0.0])))
        assert not np.array_equal(right, plain) and not np.array_equal(right, left)
        assert np.array_equal(task.render(), plain)  # restored afterwards


def test_a_task_without_a_second_demonstrator_falls_back_to_perturbed_and_says_so() -> None:
    with SimTask("push", SimCameraConfig(image_size=32)) as task:
        task.spec = dataclasses.replace(task.spec, independent_goals=False)
        goal = make_goal(task, episode_seed(1000, 1), GoalImage.INDEPENDENT, (1.0, 2.0))
    assert goal.kind is GoalImage.PERTURBED and goal.camera_offset_cm == 1.0
    assert goal.fallback == "task push has no second demonstrator: perturbed by 1 cm, 2 degrees instead"
    assert goal.record()["goal_fallback"] == goal.fallback


def test_every_builtin_task_makes_independent_goals() -> None:
    assert all(TASKS.get(name).independent_goals for name in TASKS.names())


# --- success at the end -------------------------------------------------------------------------------------


class ReplaysTheExpert:
    """Acts as the task's scripted expert does (its command as a camera motion, its gripper), and says it is
    done once the task has been solved with the expert finished for `settle` steps, as a collection ends."""

    def __init__(self, task, settle: int = 3, release_after_success: bool = False) -> None:
        self.task, self.settle, self.release = task, settle, release_after_success
        self.solved_for = 0
        original = task.step

        def step(command: np.ndarray, render: bool = True):
            result = original(command, render)
            if render:  # the controller's steps, not the goal's expert run
                self.solved_for = self.solved_for + 1 if result.success and expert_finished(task) else 0
            return result

        task.step = step

    def reset(self, seed: int | None = None) -> None:
        self.solved_for = 0

    def act(self, image: np.ndarray, goal_image: np.ndarray) -> Action:
        command = self.task.expert_action()
        if self.release and self.solved_for:  # let go of the object and hold still
            return Action(motion=np.eye(4), gripper_close=False, done=self.solved_for > 10, info={})
        motion = _camera_motion(self.task, command)
        return Action(motion=motion, gripper_close=bool(command[3] > 0), done=self.solved_for >= self.settle, info={})


def _camera_motion(task, command: np.ndarray) -> np.ndarray:
    """The camera-frame motion whose executed command is the expert's `command` (the inverse of the task's
    command_for_motion)."""
    pose = task.camera_pose()
    if task.spec.kind == "metaworld":
        world = np.clip(command[:3], -1, 1) * task.env.action_scale
        return geometry.make_transform(np.eye(3), pose[:3, :3].T @ world)
    from lmls.envs.panda_knob import TRANSLATION_UNIT, YAW_UNIT_DEG

    flange = task.arm.flange_pose()
    yaw = geometry.from_rotation_vector(np.array([0.0, 0.0, np.deg2rad(command[4] * YAW_UNIT_DEG)]))
    target = geometry.make_transform(yaw[:3, :3] @ flange[:3, :3], flange[:3, 3] + command[:3] * TRANSLATION_UNIT)
    robot = geometry.relative_transform(flange, target)
    return geometry.robot_motion_to_camera_motion(robot, task._hand_eye)


@pytest.mark.parametrize("name", sorted(n for n in TASKS.names() if not n.startswith("metaworld:")))
def test_the_scripted_expert_replayed_through_the_rollout_succeeds_at_the_end(name: str) -> None:
    """The success path of `lmls eval` works on every task: the expert, acting through the same rollout code
    (executor, gripper, stop, success flags), ends with the task solved."""
    with make_sim_task(name, SimCameraConfig(image_size=32)) as task:
        task.select_expert(0)
        controller = ReplaysTheExpert(task)
        record = run_episode(
            task, controller, episode_seed(1000, 0), task.spec.max_steps, execution=Execution("command")
        )
    assert record["success_end"] and record["success_any"] and record["stopped_by_controller"], record
    assert record["first_success_step"] is not None and record["first_success_step"] <= record["steps"]


def test_success_any_without_success_end_when_the_task_is_undone() -> None:
    """Pick-place's goal is in the air: the expert holds the puck there, and letting go drops it off the goal,
    so the episode solved the task at some step but does not end solved."""
    with SimTask("pick-place", SimCameraConfig(image_size=32)) as task:
        controller = ReplaysTheExpert(task, release_after_success=True)
        record = run_episode(task, controller, episode_seed(1000, 0), 300, execution=Execution("command"))
    assert record["success_any"] and not record["success_end"], record


# --- intervals ------------------------------------------------------------------------------------------------


def test_wilson_interval_is_scipys() -> None:
    from scipy.stats import binomtest

    for k, n in [(0, 20), (7, 20), (20, 20), (27, 50)]:
        ci = binomtest(k, n).proportion_ci(method="wilson")
        assert wilson_interval(k, n) == pytest.approx((max(0.0, ci.low), min(1.0, ci.high)), abs=1e-12)


def test_seed_interval_widens_with_seed_to_seed_spread() -> None:
    spread = seed_interval([6, 5, 27], [50, 50, 50])
    alike = seed_interval([13, 12, 13], [50, 50, 50])
    pooled = wilson_interval(38, 150)
    assert spread.estimate == pytest.approx(38 / 150) and alike.estimate == pytest.approx(38 / 150)
    assert spread.high - spread.low > 1.5 * (pooled[1] - pooled[0])  # seeds that disagree: much less certain
    assert spread.high - spread.low > 1.5 * (alike.high - alike.low)
    assert spread.low <= spread.estimate <= spread.high
    assert seed_interval([6, 5, 27], [50, 50, 50]) == spread  # a fixed random stream: reproducible
    zero = seed_interval([0, 0, 0], [50, 50, 50])
    assert zero.low == 0.0 and 0.0 < zero.high < 0.1  # never an interval of no width
    with pytest.raises(ValueError, match="need at least one seed"):
        seed_interval([51], [50])


def test_paired_difference_says_better_only_when_its_interval_excludes_zero() -> None:
    rng = np.random.default_rng(0)
    hard = rng.random(50) < 0.3  # starts that only the better method solves
    base = rng.random((3, 50)) < 0.4
    better = base | hard
    same = paired_difference(base.astype(int), base.astype(int))
    assert same.estimate == 0.0 and not same.excludes_zero()
    clear = paired_difference(better.astype(int), base.astype(int))
    assert clear.estimate > 0 and clear.low > 0 and clear.excludes_zero()
    noisy = paired_difference(base[:, :10].astype(int), (rng.random((3, 10)) < 0.4).astype(int))
    assert not noisy.excludes_zero()  # ten starts cannot tell two equal methods apart
    assert paired_difference(np.ones((3, 5)), np.zeros((3, 5))).as_list() == [1.0, 1.0]
    assert verdict(clear, 3) == "better" and verdict(same, 3) == "not distinguishable"
    assert verdict(paired_difference(base.astype(int), better.astype(int)), 3) == "worse"
    assert verdict(clear, 1).startswith("not called")  # one seed says nothing of the spread between seeds
    with pytest.raises(ValueError, match="same starts"):
        paired_difference(np.ones((3, 5)), np.zeros((3, 6)))


def test_paired_difference_of_the_same_runs_resamples_them_once_for_both_sides() -> None:
    rng = np.random.default_rng(1)
    runs = rng.random((3, 50)) < np.array([[0.15], [0.5], [0.85]])  # three runs of very different skill
    worse = runs.copy()
    for row in worse:  # the same runs under a harder condition: each loses four of its successes
        row[np.flatnonzero(row)[:4]] = False
    joint = paired_difference(worse.astype(int), runs.astype(int), same_runs=True)
    apart = paired_difference(worse.astype(int), runs.astype(int))
    assert joint.estimate == apart.estimate == pytest.approx(-4 / 50)
    assert joint.high < 0  # every draw of the runs and starts loses successes
    assert apart.low < joint.low and apart.high > 0  # drawn apart, the runs' spread swamps the loss
    with pytest.raises(ValueError, match="one row per run"):
        paired_difference(np.ones((3, 5)), np.zeros((2, 5)), same_runs=True)


def test_aggregates_report_per_seed_counts_and_comparisons_are_paired_by_start() -> None:
    def run(method: str, seed: int, outcomes: list[int]) -> dict:
        return {
            "method": method,
            "task": "push",
            "demos": 100,
            "representation": "pretrain",
            "seed": seed,
            "episodes": len(outcomes),
            "success_end": sum(outcomes),
            "success_any": sum(outcomes) + 1,
            "outcomes_end": outcomes,
        }

    starts = 40
    runs = [run("lmls", s, [1] * 30 + [0] * 10) for s in range(3)] + [run("bc", s, [1] * 5 + [0] * 35) for s in (1, 0)]
    rows = {r["method"]: r for r in _aggregate(runs)}
    assert rows["lmls"]["per_seed"] == [30, 30, 30] and rows["bc"]["seeds"] == [0, 1]
    assert rows["lmls"]["rule"] == "success_end" and rows["lmls"]["per_seed_any"] == [31, 31, 31]
    assert rows["bc"]["rate"] == pytest.approx(5 / starts)
    (comparison,) = compare_runs(runs, runs)
    assert comparison["versus"] == "bc" and comparison["difference"] == pytest.approx(25 / starts)
    assert comparison["verdict"] == "better" and comparison["seeds"] == [3, 2]
    lone_bc = [r for r in runs if r["method"] == "lmls"] + [run("bc", 0, [1] * 5 + [0] * 35)]
    (lone,) = compare_runs(lone_bc, lone_bc)
    assert lone["verdict"] == "not called: fewer than 2 seeds"  # one BC seed says nothing of its seed spread
    old = [{k: v for k, v in r.items() if k not in ("success_end", "outcomes_end")} for r in runs]
    assert {r["rule"] for r in _aggregate(old)} == {"success_any"} and compare_runs(old, old) == []


def test_a_version_2_folder_is_refused_then_migrated_once_with_its_runs(tmp_path: Path) -> None:
    """A results folder of the old protocol (one stream of starts, replica goals, success at any step) is never
    mixed with the new: it is refused, naming --migrate; migrated, its runs' counts become success_any and a
    new-protocol invocation is refused naming the options that differ."""
    from lmls.evaluation.bench import _identity, resolve
    from lmls.evaluation.bench_folder import check_folder

    out = tmp_path / "results"
    out.mkdir()
    config = BenchConfig("smoke", out=out, work=tmp_path / "work")
    identity = _identity(resolve(config))
    old = {k: v for k, v in identity.items() if k not in ("split", "goal", "goal_offset")}
    (out / "bench_config.json").write_text(json.dumps(old | {"protocol_version": 2, "evaluation.seed": 1000}))
    runs = [{"method": "lmls", "task": "push", "demos": 4, "representation": "pretrain", "seed": 0, "episodes": 2}]
    runs[0] |= {"successes": 1, "rate": 0.5}
    record = {"suite": "smoke", "config": {}, "runs": runs, "aggregates": []}
    record |= {"machine": {"platform": "p", "cpus": 2}, "wall_seconds": 1.0, "peak_rss_mb": 1.0, "finished_cells": 1}
    (out / "results.json").write_text(json.dumps(record))
    refused = f"protocol version 2, and this lmls writes version {PROTOCOL_VERSION}; .*--migrate"
    with pytest.raises(ConfigError, match=refused):
        check_folder(out, identity)
    record["config"] = {"representation": "pretrain", "image_size": 32, "pool_grid": 4, "stride": 2}
    record["config"] |= {"episodes": 2, "max_steps": 4, "split": "val", "goal": "replica"}
    (out / "results.json").write_text(json.dumps(record))
    assert migrate(config).endswith(f"migrated from protocol version 2 to {PROTOCOL_VERSION}")
    saved = json.loads((out / "bench_config.json").read_text())
    assert saved["split"] == "val" and saved["goal"] == "replica" and "evaluation.seed" not in saved
    migrated = json.loads((out / "results.json").read_text())
    assert migrated["runs"][0]["success_any"] == 1 and "successes" not in migrated["runs"][0]
    assert migrated["aggregates"][0]["rule"] == "success_any" and "any" in (out / "tables.md").read_text()
    with pytest.raises(ConfigError, match=r"goal='replica' \(now 'independent'\), split='val' \(now 'test'\)"):
        check_folder(out, identity)
    check_folder(out, _identity(resolve(dataclasses.replace(config, split="val", goal="replica"))))  # as made
    assert migrate(config).endswith("nothing to migrate")
