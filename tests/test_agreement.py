"""lmls eval --agreement: the angle to the scripted expert's motion and the gripper match, by task phase."""

from __future__ import annotations

import numpy as np

from lmls import geometry
from lmls.control.controller import Action
from lmls.envs.metaworld_tasks import SimTask
from lmls.envs.sim_camera import SimCameraConfig
from lmls.envs.starts import episode_seed
from lmls.evaluation.agreement import phase_of, step_agreement, summarise
from lmls.evaluation.rollout import Execution, run_episode
from test_protocol import ReplaysTheExpert


class Contrary(ReplaysTheExpert):
    """The expert's motion reversed, with the opposite gripper decision."""

    def act(self, image: np.ndarray, goal_image: np.ndarray) -> Action:
        action = super().act(image, goal_image)
        flipped = geometry.make_transform(np.eye(3), -action.motion[:3, 3])
        return Action(flipped, not action.gripper_close, False, {})


def episode(controller_type: type, steps: int = 90) -> dict:
    with SimTask("pick-place", SimCameraConfig(image_size=32)) as task:
        execution = Execution("command", agreement=True)
        return run_episode(task, controller_type(task), episode_seed(1000, 0), steps, execution=execution)


def test_the_expert_agrees_with_itself_in_every_phase_and_its_reverse_does_not() -> None:
    record = episode(ReplaysTheExpert)
    summary = summarise([record["agreement"]])
    assert {"approach", "grasp", "carry or turn", "solved"} <= set(summary)  # pick-place passes through each
    for phase, stats in summary.items():
        if stats["steps_with_angle"]:
            assert stats["median_angle_deg"] < 1.0 and stats["within_45_deg"] == 1.0, (phase, stats)
        assert stats["gripper_agreement"] == 1.0, (phase, stats)
    assert sum(s["steps"] for s in summary.values()) == record["steps"] - record["stopped_by_controller"]
    contrary = summarise([episode(Contrary, 20)["agreement"]])
    assert contrary["approach"]["median_angle_deg"] > 179.0 and contrary["approach"]["gripper_agreement"] == 0.0


def test_phases_come_from_meta_worlds_flags() -> None:
    assert phase_of({"near_object": 0.0, "grasp_success": 0.0}, False) == "approach"
    assert phase_of({"near_object": 1.0, "grasp_success": 0.0}, False) == "grasp"
    assert phase_of({"near_object": 1.0, "grasp_success": 1.0}, False) == "carry or turn"
    assert phase_of({"near_object": 1.0, "grasp_success": 1.0}, True) == "solved"
    assert phase_of({}, False) == "all"


def test_a_motion_without_direction_has_no_angle() -> None:
    pose = np.eye(4)
    still = step_agreement(pose, np.eye(4), True, np.array([0.5, 0, 0, 1.0]), 0.01, "approach")
    assert still == ("approach", None, True)
    right_angle = step_agreement(
        pose, geometry.make_transform(np.eye(3), np.array([0, 0.01, 0])), None, np.array([1.0, 0, 0, -1]), 0.01, "x"
    )
    assert right_angle == ("x", 90.0, None)
