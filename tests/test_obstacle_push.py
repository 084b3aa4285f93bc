"""The multimodal obstacle push: two experts that pass the wall on opposite sides; straight pushing fails."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lmls.envs.expert_run import expert_finished
from lmls.envs.metaworld_tasks import SimTask
from lmls.envs.obstacle_push import RETREAT_Z, WALL_CLEARANCE_X
from lmls.envs.sim_camera import SimCameraConfig
from lmls.envs.starts import episode_seed
from lmls.sources.collect import CollectConfig, collect


def run_expert(task: SimTask, seed: int, steps: int = 400) -> tuple[bool, float, float]:
    """(solved, min object x, max object x) of the current expert from `seed`."""
    step = task.reset(seed)
    xs = [step.state[4]]
    for _ in range(steps):
        step = task.step(task.expert_action(), render=False)
        xs.append(step.state[4])
        if step.success:
            break
    return step.success, min(xs), max(xs)


@pytest.fixture(scope="module")
def task() -> SimTask:
    with SimTask("obstacle-push", SimCameraConfig(image_size=32)) as sim:
        yield sim


def test_the_two_experts_solve_it_on_opposite_sides(task: SimTask) -> None:
    for k in range(2):
        seed = episode_seed(0, k)
        assert task.select_expert(0) == "left"
        solved, low, high = run_expert(task, seed)
        assert solved and low < -WALL_CLEARANCE_X + 0.03 and high < 0.06
        assert task.select_expert(1) == "right"
        solved, low, high = run_expert(task, seed)
        assert solved and high > WALL_CLEARANCE_X - 0.03 and low > -0.06


def test_both_experts_end_in_the_same_view_above_the_goal(task: SimTask) -> None:
    """The goal image must not say which way the puck went (revision 1: before it, each expert
    stopped with the puck 2-3 cm off the goal on its own side, and BC followed the goal's side)."""
    ends = []
    for k in range(2):
        task.select_expert(k)
        step = task.reset(1000)
        for _ in range(250):
            step = task.step(task.expert_action(), render=False)
            if step.success and expert_finished(task):
                break
        assert step.success and expert_finished(task), f"{task.expert_name} unfinished after 250 steps"
        hand, puck, goal = step.state[:3], step.state[4:7], step.state[-3:]
        assert np.linalg.norm(hand - [goal[0], goal[1], RETREAT_Z]) <= 0.01  # above the goal, fingers open
        assert np.linalg.norm(puck[:2] - goal[:2]) <= 0.02 and puck[2] < 0.03  # put down on the goal
        ends.append(hand)
    assert np.linalg.norm(ends[0] - ends[1]) <= 0.01  # the same camera pose: the same view
    # a start where the right expert dropped the puck when it slipped 2 cm in the grip, and then ran out of time
    assert task.select_expert(1) == "right" and run_expert(task, 1001, 150)[0]
    task.select_expert(0)


def test_pushing_straight_at_the_goal_is_blocked_by_the_wall(task: SimTask) -> None:
    from metaworld.policies import SawyerPushV3Policy

    task.expert = SawyerPushV3Policy()  # Meta-World's push expert heads straight for the goal
    try:
        solved = [run_expert(task, episode_seed(0, k), 250)[0] for k in range(2)]
    finally:
        task.select_expert(0)
    assert not any(solved)


def test_collect_alternates_the_experts(tmp_path: Path) -> None:
    from lmls.data.dataset import EpisodeDataset

    collect(
        CollectConfig(
            task="obstacle-push", episodes=2, out=tmp_path / "ds", camera=SimCameraConfig(image_size=32), progress=False
        )
    )
    ds = EpisodeDataset(tmp_path / "ds")
    assert [ds.episode_info(e)["expert"] for e in range(2)] == ["left", "right"]
    xs = [ds.feature(e, "observation.environment_state")[:, 4] for e in range(2)]
    assert np.min(xs[0]) < -0.1 and np.max(xs[1]) > 0.1
    assert ds.reader.lmls_section()["source"]["expert_revision"] == 1  # which experts made the demonstrations
    # both episodes end once the expert is finished: the hand above its start's goal, whichever the side
    for e in range(2):
        end = ds.feature(e, "observation.environment_state")[-1]
        assert np.linalg.norm(end[:3] - [end[-3], end[-2], RETREAT_Z]) <= 0.01
