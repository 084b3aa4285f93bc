"""Diagnostics of lmls eval: --agreement (the scripted expert's motion and gripper, by phase), --oracle-distance
and --true-dynamics."""

from __future__ import annotations

import numpy as np
import pytest

from lmls import geometry
from lmls.control.controller import Action
from lmls.envs.metaworld_tasks import DIAL_PUSH_OFFSET, TASKS, SimTask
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
    assert summary["start"]["steps"] == 1 and "all" not in summary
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
    assert phase_of({}, False) == "start"  # a reset's state: Meta-World reports no flags there
    assert phase_of({"knob_error_deg": 30.0, "success": 0.0}, False) == "all"  # a task without them
    # a task that reads its phase off its state (dial-turn): that phase, after the start and before solved
    dial = {"near_object": 0.0, "grasp_success": 1.0}  # dial-turn's flags: grasp_success is always 1
    assert phase_of(dial, False) == "carry or turn" and phase_of(dial, False, "approach") == "approach"
    assert phase_of({}, False, "approach") == "start" and phase_of(dial, True, "approach") == "solved"


def test_dial_turn_is_turning_where_its_expert_pushes_and_approaching_before() -> None:
    """Dial-turn's phase is its expert's: above the dial or still descending is the approach, the hand within
    2 cm of the push point (across and in height) is turning; the expert's own episode goes through both."""
    phase = TASKS.get("dial-turn").phase
    assert TASKS.get("door-open").phase is None  # its flags say its phase
    state = np.zeros(39)
    state[4:7] = [0.0, 0.7, 0.0]  # the dial's rim point
    push = state[4:7] + DIAL_PUSH_OFFSET
    state[:3] = push + np.array([0.0, 0.0, 0.11])  # above it, at the expert's travel height
    assert phase(state) == "approach"
    state[:3] = push + np.array([0.015, -0.01, 0.015])
    assert phase(state) == "carry or turn"
    state[:3] = push + np.array([0.025, 0.0, 0.0])
    assert phase(state) == "approach"
    with SimTask("dial-turn", SimCameraConfig(image_size=32)) as task:
        task.reset(episode_seed(1000, 0))
        phases = [phase(task.step(task.expert_action(), render=False).state) for _ in range(60)]
    first_turn = phases.index("carry or turn")  # the expert reaches the push point after about 30 steps
    assert 10 < first_turn < 50 and set(phases[:first_turn]) == {"approach"}
    assert phases[first_turn:].count("carry or turn") >= 0.9 * len(phases[first_turn:])  # then it pushes


def test_a_motion_without_direction_has_no_angle() -> None:
    pose = np.eye(4)
    still = step_agreement(pose, np.eye(4), True, np.array([0.5, 0, 0, 1.0]), 0.01, "approach")
    assert still == ("approach", None, True)
    right_angle = step_agreement(
        pose, geometry.make_transform(np.eye(3), np.array([0, 0.01, 0])), None, np.array([1.0, 0, 0, -1]), 0.01, "x"
    )
    assert right_angle == ("x", 90.0, None)


def test_a_snapshot_puts_the_simulation_back() -> None:
    with SimTask("pick-place", SimCameraConfig(image_size=32)) as task:
        task.reset(episode_seed(1000, 3))
        for _ in range(5):
            task.step(task.expert_action(), render=False)
        saved = task.snapshot()
        commands = [np.array([0.3, -0.2, -0.5, 1.0]), np.array([-0.1, 0.4, 0.2, 1.0]), np.array([0, 0, 0.6, -1.0])]
        first = [task.step(c, render=False) for c in commands]
        task.restore(saved)
        again = [task.step(c, render=False) for c in commands]
    for a, b in zip(first, again, strict=True):  # MuJoCo recomputes derived quantities: rounding apart
        np.testing.assert_allclose(a.state, b.state, rtol=0, atol=1e-12)
        assert a.reward == pytest.approx(b.reward, abs=1e-12) and a.success == b.success
    assert not np.allclose(first[-1].state, saved[2], atol=1e-4)  # the steps moved the scene


class Candidates:
    """What the oracle needs of a controller: candidate motions (here translations along x and y)."""

    def __init__(self) -> None:
        self.candidates = [np.array(v) for v in ([0.01, 0, 0], [-0.01, 0, 0], [0, 0.01, 0], [0, -0.01, 0])]

    def candidate_motion(self, index: int) -> np.ndarray:
        return geometry.make_transform(np.eye(3), self.candidates[index])


def test_the_oracle_executes_the_candidate_that_reaches_the_highest_reward() -> None:
    from lmls.evaluation.executors import EXECUTORS
    from lmls.evaluation.oracle import oracle_motion

    servo = EXECUTORS.get("servo")
    with SimTask("pick-place", SimCameraConfig(image_size=32)) as task:
        task.reset(episode_seed(1000, 3))
        controller = Candidates()
        before = task.snapshot()

        def run(motion: np.ndarray) -> tuple:
            return servo(task, motion, False, 8, 0.002, render=False)

        motion, reward = oracle_motion(task, controller, False, 4, np.random.default_rng(0), run)
        rewards = []
        for k in range(4):
            task.restore(before)
            rewards.append(run(controller.candidate_motion(k))[0].reward)
        task.restore(before)
    assert reward == max(rewards) and len(set(rewards)) > 1  # the candidates differ, and the best one won
    assert np.array_equal(motion, controller.candidate_motion(int(np.argmax(rewards))))


def test_the_oracle_needs_an_lmls_checkpoints_candidates() -> None:
    from lmls.errors import ConfigError
    from lmls.evaluation.oracle import oracle_motion, true_dynamics_motion

    with SimTask("pick-place", SimCameraConfig(image_size=32)) as task:
        task.reset(0)
        with pytest.raises(ConfigError, match="needs a Meta-World task and an LMLS checkpoint"):
            oracle_motion(task, object(), False, 4, np.random.default_rng(0), lambda m: None)
        with pytest.raises(ConfigError, match="--true-dynamics needs an LMLS checkpoint"):
            true_dynamics_motion(task, Candidates(), np.zeros(4), np.zeros(1), 4, np.random.default_rng(0), print)
        with pytest.raises(ConfigError, match="--true-dynamics needs an LMLS checkpoint"):  # no predicted distances
            true_dynamics_motion(task, SeesPixels(), None, np.zeros(1), 4, np.random.default_rng(0), print)


class SeesPixels(Candidates):
    """What --true-dynamics needs of a controller too: d of images (here the mean pixel difference from the goal)."""

    def image_distances(self, images: np.ndarray, goal_image: np.ndarray) -> np.ndarray:
        return np.abs(images.astype(float) - goal_image.astype(float)).mean(axis=(1, 2, 3))


def test_true_dynamics_executes_the_candidate_whose_reached_image_is_closest_and_rates_f() -> None:
    from lmls.evaluation.executors import EXECUTORS
    from lmls.evaluation.oracle import true_dynamics_motion

    servo = EXECUTORS.get("servo")
    with SimTask("pick-place", SimCameraConfig(image_size=32)) as task:
        step = task.reset(episode_seed(1000, 3))
        goal = np.full_like(step.image, 255)  # a white goal: d favours whichever view is brightest

        def run(motion: np.ndarray) -> tuple:
            return servo(task, motion, False, 8, 0.002)

        before = task.snapshot()
        probe = SeesPixels()
        true = []
        for k in range(4):  # d of each candidate's reached image, found independently of the oracle
            task.restore(before)
            true.append(probe.image_distances(run(probe.candidate_motion(k))[0].image[None], goal)[0])
        task.restore(before)
        true = np.array(true)
        assert len(set(true.round(9))) == 4  # the candidates reach different views
        results = {}
        for name, predicted in (("right", true.copy()), ("reversed", -true)):  # F's distances of the 4 candidates
            results[name] = true_dynamics_motion(task, probe, predicted, goal, 4, np.random.default_rng(0), run)
            task.restore(before)
    for motion, distance, _ in results.values():  # whatever F predicts, the image reached decides
        assert distance == pytest.approx(true.min()) and np.array_equal(motion, probe.candidate_motion(true.argmin()))
    right, reversed_ = results["right"][2], results["reversed"][2]
    assert right.rank_correlation == pytest.approx(1.0) and right.regret == 0.0 and right.picks_best
    assert reversed_.rank_correlation == pytest.approx(-1.0) and not reversed_.picks_best
    assert reversed_.regret == pytest.approx(true.max() - true.min())


def test_true_dynamics_summary_counts_every_step_by_phase() -> None:
    from lmls.evaluation.oracle import FitOfF, fit_record, summarise_fits

    episodes = [
        [fit_record("approach", FitOfF(0.5, 0.1, False)), fit_record("approach", FitOfF(float("nan"), 0.0, True))],
        [fit_record("carry or turn", FitOfF(-0.5, 0.3, False))],
    ]
    summary = summarise_fits(episodes)
    assert summary["overall"]["steps"] == 3 and summary["overall"]["rank_correlation"] == pytest.approx(0.0)
    assert summary["approach"] == {"steps": 2, "rank_correlation": 0.5, "regret": 0.05, "picks_best": 0.5}
    assert summary["carry or turn"]["regret"] == pytest.approx(0.3)


def _lift_trace(hand_z: list[float], object_z: list[float]) -> list[dict]:
    return [
        {"step": k + 1, "hand_after": [0.0, 0.6, h], "object_after": [0.0, 0.6, o]}
        for k, (h, o) in enumerate(zip(hand_z, object_z, strict=True))
    ]


def test_lifts_name_the_grasp_depth_the_slide_and_the_fall() -> None:
    from lmls.evaluation.lifts import lift_of, summarise_lifts

    never = _lift_trace([0.2, 0.1, 0.06, 0.05], [0.02, 0.02, 0.021, 0.025])  # nudged, never 1 cm up
    assert lift_of(never) is None and lift_of([]) is None
    # lifted at step 3 with the hand 3 cm above it; the puck slides 1 cm in the fingers and stays
    held = _lift_trace([0.1, 0.05, 0.065, 0.15, 0.25], [0.02, 0.02, 0.035, 0.115, 0.21])
    assert lift_of(held) == {"lift_step": 3, "hand_above_object_m": 0.03, "slid_m": 0.01, "fell_at": None}
    # lifted 4.5 cm below the hand, slides 1.5 cm, then out of the fingers at step 5 (still in the air)
    fell = _lift_trace([0.1, 0.065, 0.2, 0.3, 0.3, 0.3], [0.02, 0.02, 0.155, 0.24, 0.15, 0.02])
    assert lift_of(fell) == {"lift_step": 3, "hand_above_object_m": 0.045, "slid_m": 0.015, "fell_at": 5}
    records = [{"trace": t, "success_end": e} for t, e in ((never, False), (held, True), (fell, False))]
    summary = summarise_lifts(records)
    assert (summary["episodes"], summary["lifted"], summary["held"], summary["fell"]) == (3, 2, 1, 1)
    assert (summary["held_solved_end"], summary["fell_solved_end"]) == (1, 0)
    assert summary["hand_above_object_held_m"] == {"median": 0.03, "min": 0.03, "max": 0.03}
    assert summary["hand_above_object_fell_m"]["median"] == 0.045 and summary["per_episode"][0] is None
