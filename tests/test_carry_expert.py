"""push-carry: Meta-World's push with an expert that holds still while it grips, then carries the puck."""

from __future__ import annotations

import numpy as np
import pytest

from lmls.envs.carry_expert import GRIPPED_OPENING, TIGHT_XY
from lmls.envs.metaworld_tasks import SimTask
from lmls.envs.sim_camera import SimCameraConfig
from lmls.envs.starts import episode_seed


def hand_motion_while_gripping(task: SimTask, seed: int, steps: int = 300) -> tuple[bool, float]:
    """(solved, largest motion command while the expert closes the fingers and they are still open)."""
    step = task.reset(seed)
    largest = 0.0
    for _ in range(steps):
        action = task.expert_action()
        if action[3] > 0 and step.state[3] > GRIPPED_OPENING:
            largest = max(largest, float(np.abs(action[:3]).max()))
        step = task.step(action, render=False)
        if step.success:
            break
    return step.success, largest


@pytest.fixture(scope="module")
def task() -> SimTask:
    with SimTask("push-carry", SimCameraConfig(image_size=32)) as sim:
        yield sim


def test_the_carry_expert_solves_push_and_holds_still_while_it_grips(task: SimTask) -> None:
    assert task.expert_name == "carry" and task.spec.env_name == "push-v3"
    for k in range(3):
        solved, largest = hand_motion_while_gripping(task, episode_seed(0, k))
        assert solved and largest < 0.05  # commands under 0.5 mm: the hand waits for the fingers


def test_meta_worlds_push_expert_still_descends_while_it_grips(task: SimTask) -> None:
    from metaworld.policies import SawyerPushV3Policy

    task.expert = SawyerPushV3Policy()
    try:
        moving = [hand_motion_while_gripping(task, episode_seed(0, k))[1] for k in range(3)]
    finally:
        task.select_expert(0)
    assert min(moving) > 0.3  # it closes from about 10 cm above the puck, on the way down


def test_the_correcting_expert_arrives_beside_the_puck_and_slides_onto_it() -> None:
    with SimTask("push-correct", SimCameraConfig(image_size=32)) as sim:
        assert sim.expert_name == "correct"
        offsets = []
        for k in range(3):
            step = sim.reset(episode_seed(0, k))
            offsets.append(sim.expert.offset.copy())
            at_grip_height, slid = None, 0.0
            for _ in range(300):
                action = sim.expert_action()
                if sim.expert.phase == "slide":
                    if at_grip_height is None:
                        at_grip_height = float(np.linalg.norm(step.state[:2] - step.state[4:6]))
                    slid = max(slid, float(np.abs(action[:2]).max()))
                step = sim.step(action, render=False)
                if step.success:
                    break
            assert step.success and np.linalg.norm(offsets[-1]) <= 0.015
            assert at_grip_height is not None and at_grip_height > TIGHT_XY  # it arrived beside the puck
            assert slid > 0.02  # and moved sideways onto it at grip height before gripping
        sim.reset(episode_seed(0, 0))
        np.testing.assert_array_equal(sim.expert.offset, offsets[0])  # drawn from the reset's seed
        assert len({tuple(o) for o in offsets}) == 3
