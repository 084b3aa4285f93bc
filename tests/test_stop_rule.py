"""The stop rule d(i_t, i_g) < lambda, chosen on val evaluations from their recorded traces.

The sweep's claim is exactness: an evaluation run without a stop says, for every lambda, how the evaluation run
with that lambda would have ended. The test runs both and compares.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lmls.cli import main
from lmls.control.controller import Action
from lmls.envs.metaworld_tasks import SimTask
from lmls.envs.sim_camera import SimCameraConfig
from lmls.envs.starts import episode_seed
from lmls.errors import ConfigError
from lmls.evaluation.rollout import Execution, run_episode
from lmls.evaluation.stop_rule import (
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
    and not at its end), reporting the puck's distance to the goal as its d(i_t, i_g) and stopping below `stop`."""

    def __init__(self, task: SimTask, stop: float | None = None) -> None:
        super().__init__(task, release_after_success=True)
        self.stop = stop

    def act(self, image: np.ndarray, goal_image: np.ndarray) -> Action:
        action = super().act(image, goal_image)
        distance = float(np.linalg.norm(self.task._state[4:7] - self.task.env._target_pos))
        done = action.done or (self.stop is not None and distance < self.stop)
        return Action(action.motion, action.gripper_close, done, {"distance": distance})


def pick_place_episode(stop: float | None) -> dict:
    with SimTask("pick-place", SimCameraConfig(image_size=32)) as task:
        controller = ExpertReportingTheObjectsDistance(task, stop)
        return run_episode(task, controller, episode_seed(1000, 0), 120, execution=Execution("command"))


def test_the_sweep_says_exactly_how_a_stopped_episode_ends() -> None:
    free = pick_place_episode(None)
    assert free["success_any"] and not free["success_end"]  # solved, then undone
    assert len(free["distance_trace"]) == len(free["solved_trace"]) == free["steps"]
    assert not free["solved_trace"][0] and any(free["solved_trace"])
    # a lambda the puck's distance crosses while it is held on the goal, and one it crosses on the way there
    for stop in (0.06, 0.15):
        predicted = outcome_with_stop(free, stop)
        stopped = pick_place_episode(stop)
        assert stopped["stopped_by_controller"]
        assert predicted == (stopped["success_end"], stopped["steps"]), stop
        assert stopped["distance_trace"] == free["distance_trace"][: stopped["steps"]]  # the same episode, cut
    assert outcome_with_stop(free, 0.06)[0]  # stopping on the goal keeps the task solved
    assert not outcome_with_stop(free, 0.15)[0]  # stopping on the way does not
    assert outcome_with_stop(free, None) == (False, free["steps"])
    assert outcome_with_stop(free, -1.0) == (False, free["steps"])  # never crossed: runs to its own end


def record(distances: list[float | None], solved: list[bool], end: bool) -> dict:
    return {"distance_trace": distances, "solved_trace": solved, "success_end": end, "steps": len(distances)}


def write_eval(folder: Path, records: list[dict], split: str = "val", task: str = "push", stop=None) -> Path:
    folder.mkdir(parents=True)
    info = {
        "task": task,
        "split": split,
        "goal": "independent",
        "controller": "lmls",
        "config": {"planner": {"stop_distance": stop}},
        "records": records,
    }
    (folder / "eval_info.json").write_text(json.dumps(info))
    return folder


def test_the_choice_is_the_best_mean_rate_and_no_stop_wins_ties(tmp_path: Path) -> None:
    # seed A: solved at steps 2-3 then undone; seed B: solved from step 3 to its end
    a = [record([-0.1, -0.5, -0.9, -0.4], [False, False, True, False], False)] * 2
    b = [record([-0.2, -0.3, -0.8, -0.85], [False, False, True, True], True)] * 2
    evaluations = [read_evaluation(write_eval(tmp_path / n, r))[0] for n, r in (("a", a), ("b", b))]
    sweep = choose_stop(sweep_stop(evaluations, "push", candidates=50))
    assert sweep.stops[0] is None and sweep.successes[0] == [0, 2]
    assert sweep.chosen is not None and -0.9 < sweep.chosen <= -0.5 + 1e-12  # stops at step 3 in both
    best = sweep.stops.index(sweep.chosen)
    assert sweep.successes[best] == [2, 2] and sweep.rate(best) == 1.0
    assert sweep.chosen == min(s for j, s in enumerate(sweep.stops) if s is not None and sweep.rate(j) == 1.0)
    flat = [read_evaluation(write_eval(tmp_path / "c", b))[0]]  # every stop ties or loses: no stop
    assert choose_stop(sweep_stop(flat, "push")).chosen is None


def test_lambdas_below_the_evaluations_own_stop_are_not_tried(tmp_path: Path) -> None:
    records = [record([-0.1, -0.3, -0.6], [False, False, True], True)]
    evaluation = read_evaluation(write_eval(tmp_path / "e", records, stop=-0.5))[0]
    assert evaluation.stop_distance == -0.5
    stops = sweep_stop([evaluation], "push").stops
    assert stops[0] is None and all(s >= -0.5 for s in stops[1:])


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda f: write_eval(f, [record([-0.1], [False], False)], split="test"), "val starts only"),
        (lambda f: write_eval(f, [{"success_end": True, "steps": 1}]), "no distance_trace"),
        (lambda f: write_eval(f, [record([None, None], [False, True], True)]), "reports no distance"),
        (lambda f: write_eval(f, []), "no episode records"),
        (lambda f: f.mkdir(), "no eval_info.json"),
    ],
    ids=["test split", "old records", "no distance", "no records", "not an evaluation"],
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
    assert "chosen: --planner.stop-distance" in printed and "<- chosen" in printed and "no stop" in printed
    written = json.loads(out.read_text())
    assert written["chosen_stop_distance"] is not None and written["sweep"][0]["stop_distance"] is None
    assert written["sweep"][0]["successes"] == [0]
    assert max(row["successes"][0] for row in written["sweep"]) == 1
