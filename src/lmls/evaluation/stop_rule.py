"""`lmls stop-rule`: choose the planner's stop distance lambda on val-split evaluations.

The paper's planner ends an episode once C_g(i_t) = d(i_t, i_g) < lambda. An evaluation records, for every
controller step, the distance d(i_t, i_g) of the image the controller acted on and whether that state solves
the task (`distance_trace`, `solved_trace` in each record). A controller that stops at lambda runs exactly the
same episode up to its first step with d < lambda and ends there, so every lambda's success_end is read off
one evaluation run without a stop, exactly, with no new rollout: the planner's choices do not depend on
lambda, and the episode before the stop is the same one.

The choice is made on the val starts only (test-split evaluations are refused); evaluate the chosen lambda
once on the test starts (`lmls eval --split test --planner.stop-distance LAMBDA`) to report it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from lmls.atomic import write_text
from lmls.config_io import read_json
from lmls.errors import ConfigError

__all__ = ["StopRuleConfig", "StopSweep", "choose_stop", "outcome_with_stop", "sweep_stop"]


@dataclass
class StopRuleConfig:
    """Choose the stop distance lambda (stop once d(i_t, i_g) < lambda) from val-split evaluations."""

    evaluations: Annotated[list[Path], tyro.conf.Positional]
    """Evaluation folders (or their eval_info.json) of one task on the val starts, typically one per training
    seed; each made by `lmls eval --split val` of an LMLS checkpoint without a stop distance (or a lower one)."""
    candidates: int = 200
    """Values of lambda tried: quantiles of the distances the evaluations recorded, plus no stop."""
    out: Path | None = None
    """Write the sweep (every lambda's success per evaluation, the choice) to this JSON file."""

    def __post_init__(self) -> None:
        if not self.evaluations:
            raise ConfigError("give at least one evaluation folder")
        if self.candidates < 1:
            raise ConfigError(f"candidates must be >= 1, got {self.candidates}")


@dataclass(frozen=True)
class Evaluation:
    """What a sweep needs of one evaluation."""

    path: Path
    records: list[dict]
    stop_distance: float | None
    """The lambda the evaluation itself ran with (None: no stop); smaller values cannot be read off it."""


@dataclass
class StopSweep:
    """Every tried lambda's successes (success_end) per evaluation, and the chosen lambda."""

    task: str
    paths: list[str]
    episodes: list[int]
    stops: list[float | None]
    """The lambdas tried, None (no stop) first, then increasing."""
    successes: list[list[int]]
    """successes[j][e]: episodes of evaluation e solved at their end under stops[j]."""
    mean_steps: list[float]
    chosen: float | None = None
    reason: str = ""
    extra: dict = field(default_factory=dict)

    def rate(self, j: int) -> float:
        return float(np.mean([k / n for k, n in zip(self.successes[j], self.episodes, strict=True)]))

    def as_record(self) -> dict:
        return {
            "task": self.task,
            "evaluations": self.paths,
            "episodes": self.episodes,
            "rule": "success_end under 'stop once d(i_t, i_g) < lambda', read off each evaluation's traces",
            "chosen_stop_distance": self.chosen,
            "reason": self.reason,
            "sweep": [
                {"stop_distance": s, "successes": k, "mean_rate": self.rate(j), "mean_steps": self.mean_steps[j]}
                for j, (s, k) in enumerate(zip(self.stops, self.successes, strict=True))
            ],
        }


def outcome_with_stop(record: dict, stop: float | None) -> tuple[bool, int]:
    """(success_end, steps) of the episode `record` had its controller stopped once d(i_t, i_g) < `stop`."""
    if stop is not None:
        for step, (distance, solved) in enumerate(zip(record["distance_trace"], record["solved_trace"], strict=True)):
            if distance is not None and distance < stop:
                return bool(solved), step + 1
    return bool(record["success_end"]), int(record["steps"])


def read_evaluation(path: Path) -> tuple[Evaluation, dict]:
    """An evaluation folder's records and stop distance, refused unless a sweep can use it."""
    file = path if path.name == "eval_info.json" else path / "eval_info.json"
    if not file.is_file():
        raise ConfigError(f"{path}: no eval_info.json (an `lmls eval` output folder?)")
    info = read_json(file, ConfigError)
    records = info.get("records")
    if not isinstance(records, list) or not records:
        raise ConfigError(f"{file}: no episode records")
    if info.get("split") != "val":
        raise ConfigError(
            f"{file}: an evaluation on the {info.get('split')!r} starts; lambda is chosen on the val starts only "
            "(lmls eval --split val), and the test starts report the choice"
        )
    if any("distance_trace" not in r or "solved_trace" not in r for r in records):
        raise ConfigError(f"{file}: its records have no distance_trace (made before lmls recorded it); run it again")
    if all(all(d is None for d in r["distance_trace"]) for r in records):
        raise ConfigError(f"{file}: the {info.get('controller')!r} controller reports no distance d(i_t, i_g)")
    planner = info.get("config", {}).get("planner", {})
    stop = planner.get("stop_distance") if isinstance(planner, dict) else None
    return Evaluation(file.parent, records, None if stop is None else float(stop)), info


def sweep_stop(evaluations: Sequence[Evaluation], task: str, candidates: int = 200) -> StopSweep:
    """success_end of every evaluation under no stop and under `candidates` lambdas (quantiles of the recorded
    distances, no lower than any evaluation's own stop distance)."""
    distances = np.array(
        [d for e in evaluations for r in e.records for d in r["distance_trace"] if d is not None], dtype=np.float64
    )
    floor = max((e.stop_distance for e in evaluations if e.stop_distance is not None), default=-math.inf)
    grid = np.unique(np.quantile(distances, np.linspace(0.0, 1.0, candidates)))
    stops: list[float | None] = [None] + [float(s) for s in grid if s >= floor]
    successes, mean_steps = [], []
    for stop in stops:
        outcomes = [[outcome_with_stop(r, stop) for r in e.records] for e in evaluations]
        successes.append([sum(solved for solved, _ in o) for o in outcomes])
        mean_steps.append(float(np.mean([steps for o in outcomes for _, steps in o])))
    return StopSweep(
        task, [str(e.path) for e in evaluations], [len(e.records) for e in evaluations], stops, successes, mean_steps
    )


def choose_stop(sweep: StopSweep) -> StopSweep:
    """Picks the lambda with the highest mean success rate over the evaluations; of equals, no stop first, then
    the smallest lambda (the rule that ends the fewest episodes early)."""
    rates = [sweep.rate(j) for j in range(len(sweep.stops))]
    best = int(np.argmax(rates))  # the first maximum: None, then increasing lambda
    sweep.chosen = sweep.stops[best]
    off = rates[0]
    if sweep.chosen is None:
        sweep.reason = f"no lambda beats running to the step limit ({100 * off:.1f}% solved at the end)"
    else:
        sweep.reason = (
            f"lambda {sweep.chosen:.4f} ends {100 * rates[best]:.1f}% of val episodes solved, against "
            f"{100 * off:.1f}% without a stop"
        )
    return sweep


def run_stop_rule(config: StopRuleConfig) -> StopSweep:
    """`lmls stop-rule`: reads the evaluations, sweeps lambda, chooses, optionally writes the sweep."""
    read = [read_evaluation(Path(p)) for p in config.evaluations]
    tasks = {info.get("task") for _, info in read}
    if len(tasks) > 1:
        raise ConfigError(f"evaluations of different tasks ({', '.join(sorted(map(str, tasks)))}): one task at a time")
    goals = {info.get("goal") for _, info in read}
    if len(goals) > 1:
        raise ConfigError(f"evaluations with different goal images ({', '.join(sorted(map(str, goals)))})")
    sweep = choose_stop(sweep_stop([e for e, _ in read], str(tasks.pop()), config.candidates))
    if config.out is not None:
        write_text(config.out, json.dumps(sweep.as_record(), indent=2) + "\n")
    return sweep


def sweep_table(sweep: StopSweep, rows: int = 12) -> list[str]:
    """A few lines of the sweep for the terminal: no stop, evenly spaced lambdas, and the chosen one."""
    picks = {0, int(np.argmax([sweep.rate(j) for j in range(len(sweep.stops))]))}
    picks |= (
        {int(j) for j in np.linspace(1, len(sweep.stops) - 1, min(rows, len(sweep.stops) - 1))}
        if len(sweep.stops) > 1
        else set()
    )
    lines = ["  lambda     solved at the end (per evaluation)   mean rate   mean steps"]
    for j in sorted(picks):
        stop = "no stop" if sweep.stops[j] is None else f"{sweep.stops[j]:.4f}"
        counts = ", ".join(f"{k}/{n}" for k, n in zip(sweep.successes[j], sweep.episodes, strict=True))
        mark = "  <- chosen" if sweep.stops[j] == sweep.chosen else ""
        lines.append(f"  {stop:<9}  {counts:<36} {100 * sweep.rate(j):6.1f}%   {sweep.mean_steps[j]:8.1f}{mark}")
    return lines
