"""Stop tests (the paper's d(i_t, i_g) < lambda, patience, rise), chosen on val evaluations from their traces.

The sweep's claim is exactness: an evaluation run without a stop says, for every stop test, how the evaluation
run with that test would have ended. The tests run both and compare.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lmls.cli import main
from lmls.control.config import PlannerConfig
from lmls.control.controller import Action
from lmls.control.stop_test import StopTest
from lmls.envs.metaworld_tasks import SimTask
from lmls.envs.sim_camera import SimCameraConfig
from lmls.envs.starts import episode_seed
from lmls.errors import ConfigError
from lmls.evaluation.rollout import Execution, run_episode
from lmls.evaluation.stop_rule import (
    FAMILIES,
    StopRuleConfig,
    choose_stop,
    outcome_with_stop,
    read_evaluation,
    run_stop_rule,
    sweep_stop,
)
from test_protocol import ReplaysTheExpert


class ExpertReportingTheObjectsDistance(ReplaysTheExpert):
    """Pick-place's expert that lets go of the puck once it is on the goal (so the episode is solved at some step
    and not at its end), reporting the puck's distance to the goal as its d(i_t, i_g) and stopping by `stop`, as
    the planners do."""

    def __init__(self, task: SimTask, stop: StopTest) -> None:
        super().__init__(task, release_after_success=True)
        self.test = stop

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.stop = self.test.start()

    def act(self, image: np.ndarray, goal_image: np.ndarray) -> Action:
        action = super().act(image, goal_image)
        distance = float(np.linalg.norm(self.task._state[4:7] - self.task.env._target_pos))
        done = self.stop.update(distance) or action.done
        return Action(action.motion, action.gripper_close, done, {"distance": distance})


def pick_place_episode(stop: StopTest) -> dict:
    with SimTask("pick-place", SimCameraConfig(image_size=32)) as task:
        controller = ExpertReportingTheObjectsDistance(task, stop)
        return run_episode(task, controller, episode_seed(1000, 0), 120, execution=Execution("command"))


def test_the_sweep_says_exactly_how_a_stopped_episode_ends() -> None:
    free = pick_place_episode(StopTest())
    assert free["success_any"] and not free["success_end"]  # solved, then undone
    assert len(free["distance_trace"]) == len(free["solved_trace"]) == free["steps"]
    assert not free["solved_trace"][0] and any(free["solved_trace"])
    # thresholds the puck's distance crosses while it is held on the goal and on the way there; near the goal
    # the distance stops falling once the puck is held there (patience) and rises once it is let go (rise);
    # patience alone fires while the hand approaches a puck that has not moved yet
    tests = [StopTest(0.06), StopTest(0.15), StopTest(0.1, patience=3), StopTest(patience=3), StopTest(0.1, rise=0.01)]
    tests.append(StopTest(-1.0))
    for test in tests:
        predicted = outcome_with_stop(free, test)
        stopped = pick_place_episode(test)
        assert predicted == (stopped["success_end"], stopped["steps"]), test
        assert stopped["distance_trace"] == free["distance_trace"][: stopped["steps"]]  # the same episode, cut
        assert stopped["stopped_by_controller"] == (test.first_stop(free["distance_trace"]) is not None)
    assert outcome_with_stop(free, StopTest(0.06))[0]  # stopping on the goal keeps the task solved
    assert not outcome_with_stop(free, StopTest(0.15))[0]  # stopping on the way does not
    assert (
        outcome_with_stop(free, StopTest(0.1, patience=3))[0] and outcome_with_stop(free, StopTest(0.1, rise=0.01))[0]
    )
    assert outcome_with_stop(free, StopTest(patience=3)) == (False, 4)  # the puck's distance did not change
    assert outcome_with_stop(free, StopTest()) == outcome_with_stop(free, StopTest(-1.0)) == (False, free["steps"])


traces = st.lists(st.one_of(st.none(), st.floats(-1, 1)), max_size=40)
tests = st.builds(
    StopTest,
    st.one_of(st.none(), st.floats(-1, 1)),
    st.one_of(st.none(), st.integers(1, 6)),
    st.one_of(st.none(), st.floats(0.001, 0.5)),
)


@settings(max_examples=300, derandomize=True, deadline=None)
@given(trace=traces, test=tests)
def test_the_planners_step_by_step_test_and_the_sweeps_replay_agree(trace: list, test: StopTest) -> None:
    state = test.start()
    fired = next((t for t, d in enumerate(trace) if state.update(d)), None)
    assert fired == test.first_stop(trace)


def test_the_planner_config_gives_the_test_and_refuses_nonsense() -> None:
    assert StopTest.of(PlannerConfig(stop_distance=-0.9, stop_patience=8)) == StopTest(-0.9, 8, None)
    assert StopTest.of(PlannerConfig()).never and StopTest.of(PlannerConfig()).options() == "(no stop)"
    assert StopTest(-0.9, 8).options() == "--planner.stop-distance -0.9 --planner.stop-patience 8"
    with pytest.raises(ConfigError, match="stop_patience must be >= 1"):
        PlannerConfig(stop_patience=0)
    with pytest.raises(ConfigError, match="stop_rise must be > 0"):
        PlannerConfig(stop_rise=-0.1)


def record(distances: list[float | None], solved: list[bool], end: bool) -> dict:
    return {"distance_trace": distances, "solved_trace": solved, "success_end": end, "steps": len(distances)}


def write_eval(folder: Path, records: list[dict], split: str = "val", task: str = "push", stop=None) -> Path:
    folder.mkdir(parents=True)
    info = {
        "task": task,
        "split": split,
        "goal": "independent",
        "controller": "lmls",
        "config": {"planner": {"stop_distance": stop, "stop_patience": None, "stop_rise": None}},
        "records": records,
    }
    (folder / "eval_info.json").write_text(json.dumps(info))
    return folder


def test_the_choice_is_the_best_mean_rate_and_simpler_tests_win_ties(tmp_path: Path) -> None:
    # seed A: solved at steps 2-3 then undone; seed B: solved from step 3 to its end
    a = [record([-0.1, -0.5, -0.9, -0.4], [False, False, True, False], False)] * 2
    b = [record([-0.2, -0.3, -0.8, -0.85], [False, False, True, True], True)] * 2
    evaluations = [read_evaluation(write_eval(tmp_path / n, r))[0] for n, r in (("a", a), ("b", b))]
    sweep = choose_stop(sweep_stop(evaluations, "push", FAMILIES, thresholds=50))
    assert sweep.tests[0].never and sweep.successes[0] == [0, 2]
    chosen = sweep.chosen  # a threshold does it, and thresholds are tried before patience and rise
    assert chosen.patience is None and chosen.rise is None and -0.9 < chosen.distance <= -0.5 + 1e-12
    assert sweep.successes[sweep.best] == [2, 2] and sweep.rate(sweep.best) == 1.0
    assert chosen.distance == min(t.distance for j, t in enumerate(sweep.tests) if t.distance and sweep.rate(j) == 1)
    flat = [read_evaluation(write_eval(tmp_path / "c", b))[0]]  # every stop ties or loses: no stop
    assert choose_stop(sweep_stop(flat, "push", FAMILIES)).chosen.never


def test_a_test_on_the_episodes_own_distances_beats_one_threshold(tmp_path: Path) -> None:
    """Two goals whose solved views sit at different distances: no threshold stops both solved, patience does."""
    near = record([-0.2, -0.6, -0.95, -0.95, -0.95, -0.7], [False, False, True, True, True, False], False)
    far = record([-0.1, -0.3, -0.5, -0.5, -0.5, -0.2], [False, False, True, True, True, False], False)
    evaluation = read_evaluation(write_eval(tmp_path / "e", [near, far]))[0]
    thresholds = choose_stop(sweep_stop([evaluation], "push", ("threshold",)))
    assert thresholds.successes[thresholds.best] == [1]
    both = choose_stop(sweep_stop([evaluation], "push", FAMILIES))
    assert both.successes[both.best] == [2] and both.chosen.patience is not None


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: write_eval(f, [record([-0.1], [False], False)], split="test"), "val starts only"),
        (lambda f: write_eval(f, [{"success_end": True, "steps": 1}]), "no distance_trace"),
        (lambda f: write_eval(f, [record([None, None], [False, True], True)]), "reports no distance"),
        (lambda f: write_eval(f, []), "no episode records"),
        (lambda f: f.mkdir(), "no eval_info.json"),
        (lambda f: write_eval(f, [record([-0.1], [False], False)], stop=-0.5), "evaluated with a stop"),
    ],
    ids=["test split", "old records", "no distance", "no records", "not an evaluation", "stopped"],
)
def test_evaluations_a_sweep_cannot_use_are_refused(tmp_path: Path, change, message: str) -> None:
    change(tmp_path / "e")
    with pytest.raises(ConfigError, match=message):
        read_evaluation(tmp_path / "e")


def test_evaluations_of_different_tasks_are_refused(tmp_path: Path) -> None:
    push = write_eval(tmp_path / "push", [record([-0.1], [False], False)])
    door = write_eval(tmp_path / "door", [record([-0.1], [False], False)], task="door-open")
    with pytest.raises(ConfigError, match="different tasks"):
        run_stop_rule(StopRuleConfig(evaluations=[push, door]))


def test_the_command_prints_the_choice_and_writes_the_sweep(tmp_path: Path, capsys) -> None:
    a = write_eval(tmp_path / "a", [record([-0.1, -0.5, -0.9, -0.4], [False, False, True, False], False)])
    out = tmp_path / "sweep.json"
    assert main(["stop-rule", str(a), "--out", str(out)]) in (0, None)
    printed = capsys.readouterr().out
    assert "chosen: --planner.stop-distance" in printed and "<- chosen" in printed and "(no stop)" in printed
    written = json.loads(out.read_text())
    assert written["chosen"]["stop_distance"] is not None and written["sweep"][0]["stop_distance"] is None
    assert written["sweep"][0]["successes"] == [0]
    assert max(row["successes"][0] for row in written["sweep"]) == 1


def test_cross_fitting_scores_each_fold_under_the_test_chosen_on_the_others(tmp_path: Path, capsys) -> None:
    from lmls.evaluation.stop_rule import cross_fit

    def seeded(records: list[dict]) -> list[dict]:
        return [{**r, "seed": 100 + j} for j, r in enumerate(records)]

    # every start is solved at step 3 only: a threshold chosen on either half stops the other half there too
    undone = record([-0.1, -0.5, -0.9, -0.4], [False, False, True, False], False)
    same = [read_evaluation(write_eval(tmp_path / n, seeded([undone] * 4)))[0] for n in ("a", "b")]
    held = cross_fit(same, "push", 2)
    assert held["successes"] == [4, 4] and held["successes_without_stop"] == [0, 0] and held["difference"] == 1.0
    assert all(c["stop_distance"] is not None for c in held["chosen_per_fold"])
    assert main(["stop-rule", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "s.json")]) in (0, None)
    assert "held out (2 folds of the starts" in capsys.readouterr().out
    assert json.loads((tmp_path / "s.json").read_text())["cross_fit"]["successes"] == [4, 4]
    # even starts want a stop at -0.9, odd ones are solved only at their end, after passing -0.9 unsolved: each
    # half's choice is wrong for the other, which the in-sample best hides
    late = record([-0.2, -0.9, -0.95, -0.97], [False, False, False, True], True)
    mixed = [read_evaluation(write_eval(tmp_path / "m", seeded([undone, late] * 2)))[0]]
    held = cross_fit(mixed, "push", 2)
    assert held["chosen_per_fold"][0]["stop_distance"] is None  # fold 0 (even) held out: chosen on the odd
    assert held["chosen_per_fold"][1]["stop_distance"] is not None
    assert held["outcomes"] == [[0, 0, 0, 0]] and held["successes_without_stop"] == [2]
    assert held["difference"] == -0.5 and held["ci95"][1] <= 0
    in_sample = choose_stop(sweep_stop(mixed, "push", FAMILIES))
    assert in_sample.chosen.never and in_sample.successes[in_sample.best] == [2]
    with pytest.raises(ConfigError, match="at least 5 episodes"):
        cross_fit(mixed, "push", 5)
    other = read_evaluation(write_eval(tmp_path / "o", [{**r, "seed": 7} for r in [undone] * 4]))[0]
    with pytest.raises(ConfigError, match="same starts"):
        cross_fit([same[0], other], "push", 2)
    with pytest.raises(ConfigError, match="cross_fit"):
        StopRuleConfig(evaluations=[tmp_path / "a"], cross_fit=1)
