"""`lmls stop-rule`: choose when the planner says it is done, on val-split evaluations.

The paper's planner ends an episode once d(i_t, i_g) < lambda; `lmls.control.stop_test` adds two tests on the
episode's own distances (no new low for k steps; a rise of delta above the episode's low). An evaluation
records, for every controller step, the distance d(i_t, i_g) of the image the controller acted on and whether
that state solves the task (`distance_trace`, `solved_trace` in each record). A controller with a stop test
runs exactly the same episode up to the step the test fires and ends there, so every test's success_end is
read off one evaluation run without a stop, exactly, with no new rollout: the planner's choices do not depend
on the stop, and the episode before it is the same one.

The choice is made on the val starts only (test-split evaluations are refused); evaluate the chosen test once
on the test starts (`lmls eval --split test --planner.stop-...`) to report it.

The best of a few hundred tests, scored on the episodes it was chosen on, flatters itself. `cross_fit` says
how much of its gain holds on starts it was not chosen on: the starts are dealt into folds (start j into fold
j mod K), each fold is scored under the test chosen on the other folds' starts of every evaluation, and the
folds' outcomes are paired with running to the step limit on the same starts.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from lmls.atomic import write_text
from lmls.config_io import read_json
from lmls.control.stop_test import StopTest
from lmls.errors import ConfigError

__all__ = [
    "FAMILIES",
    "StopRuleConfig",
    "StopSweep",
    "candidate_tests",
    "choose_stop",
    "cross_fit",
    "held_out_evaluation",
    "outcome_with_stop",
    "sweep_stop",
]

Family = Literal["threshold", "patience", "rise"]
FAMILIES: tuple[Family, ...] = ("threshold", "patience", "rise")
"""Every family of stop tests, in the order ties are broken."""

PATIENCES = (2, 3, 5, 8, 12, 20, 30)
"""Steps without a new low tried by the patience family."""
RISES = (0.002, 0.005, 0.01, 0.02, 0.04)
"""Rises above the episode's low tried by the rise family (cosine units)."""


@dataclass
class StopRuleConfig:
    """Choose when the planner stops (--planner.stop-distance/-patience/-rise) from val-split evaluations."""

    evaluations: Annotated[list[Path], tyro.conf.Positional]
    """Evaluation folders (or their eval_info.json) of one task on the val starts, typically one per training
    seed; each made by `lmls eval --split val` of an LMLS checkpoint without a stop."""
    families: tuple[Family, ...] = FAMILIES
    """Stop tests tried: threshold (d < lambda, the paper's), patience (no new low of d for k steps, with or
    without a lambda) and rise (d this far above the episode's low, with or without a lambda)."""
    thresholds: int = 100
    """Values of lambda tried alone: quantiles of the distances the evaluations recorded (a fifth as many
    with patience and rise)."""
    cross_fit: int = 2
    """Folds of the starts for the held-out estimate: each fold scored under the test chosen on the others
    (0: off; needs evaluations of the same starts; skipped where one has fewer episodes than folds)."""
    out: Path | None = None
    """Write the sweep (every test's success per evaluation, the choice, the cross-fit) to this JSON file."""

    def __post_init__(self) -> None:
        if not self.evaluations:
            raise ConfigError("give at least one evaluation folder")
        if self.thresholds < 1:
            raise ConfigError(f"thresholds must be >= 1, got {self.thresholds}")
        if self.cross_fit < 0 or self.cross_fit == 1:
            raise ConfigError(f"cross_fit must be 0 (off) or >= 2 folds, got {self.cross_fit}")
        if not self.families:
            raise ConfigError("give at least one family: threshold, patience or rise")


@dataclass(frozen=True)
class Evaluation:
    """What a sweep needs of one evaluation."""

    path: Path
    records: list[dict]


@dataclass
class StopSweep:
    """Every tried stop test's successes (success_end) per evaluation, and the chosen test."""

    task: str
    paths: list[str]
    episodes: list[int]
    tests: list[StopTest]
    """The tests tried, no stop first."""
    successes: list[list[int]]
    """successes[j][e]: episodes of evaluation e solved at their end under tests[j]."""
    mean_steps: list[float]
    chosen: StopTest = field(default_factory=StopTest)
    reason: str = ""
    held_out: dict | None = None
    """`cross_fit`'s record, where one was made."""

    def rate(self, j: int) -> float:
        return float(np.mean([k / n for k, n in zip(self.successes[j], self.episodes, strict=True)]))

    @property
    def best(self) -> int:
        return self.tests.index(self.chosen)

    def as_record(self) -> dict:
        return {
            "task": self.task,
            "evaluations": self.paths,
            "episodes": self.episodes,
            "rule": "success_end under each stop test, read off each evaluation's per-step traces",
            "chosen": self.chosen.as_dict(),
            "reason": self.reason,
            "sweep": [
                {**t.as_dict(), "successes": k, "mean_rate": self.rate(j), "mean_steps": self.mean_steps[j]}
                for j, (t, k) in enumerate(zip(self.tests, self.successes, strict=True))
            ],
            **({"cross_fit": self.held_out} if self.held_out is not None else {}),
        }


def outcome_with_stop(record: dict, test: StopTest) -> tuple[bool, int]:
    """(success_end, steps) of the episode `record` had its controller stopped by `test`."""
    stop = test.first_stop(record["distance_trace"])
    if stop is None:
        return bool(record["success_end"]), int(record["steps"])
    return bool(record["solved_trace"][stop]), stop + 1


def held_out_evaluation(info: dict, held_out: dict) -> dict:
    """An evaluation without a stop (eval_info.json's contents, one of `held_out`'s cross-fitted evaluations)
    scored as `cross_fit` scores it: each start under the test chosen on the other folds' starts. Each record's
    success_end and steps become those of the episode cut where its fold's test fires (`stopped_at`: that
    step, None where it never fires), success_any whether it was solved at any controller step up to there;
    the counts and Wilson intervals are recomputed. The records keep their traces."""
    from lmls.evaluation.statistics import wilson_interval

    tests = [StopTest.of_record(chosen) for chosen in held_out["chosen_per_fold"]]
    records = []
    for j, record in enumerate(info["records"]):
        stop = tests[j % held_out["folds"]].first_stop(record["distance_trace"])
        if stop is None:
            records.append(record | {"stopped_at": None})
            continue
        solved = record["solved_trace"][: stop + 1]
        cut = {"success_end": bool(solved[-1]), "success_any": any(solved), "steps": stop + 1, "stopped_at": stop}
        records.append(record | cut)
    n = len(records)
    successes = sum(bool(r["success_end"]) for r in records)
    successes_any = sum(bool(r["success_any"]) for r in records)
    return info | {
        "records": records,
        "successes": successes,
        "success_rate": successes / n,
        "ci95": list(wilson_interval(successes, n)),
        "successes_any": successes_any,
        "success_rate_any": successes_any / n,
        "ci95_any": list(wilson_interval(successes_any, n)),
        "stop_scoring": held_out["rule"],
    }


def read_evaluation(path: Path) -> tuple[Evaluation, dict]:
    """An evaluation folder's records, refused unless a sweep can use it."""
    file = path if path.name == "eval_info.json" else path / "eval_info.json"
    if not file.is_file():
        raise ConfigError(f"{path}: no eval_info.json (an `lmls eval` output folder?)")
    info = read_json(file, ConfigError)
    records = info.get("records")
    if not isinstance(records, list) or not records:
        raise ConfigError(f"{file}: no episode records")
    if info.get("split") != "val":
        raise ConfigError(
            f"{file}: an evaluation on the {info.get('split')!r} starts; stops are chosen on the val starts only "
            "(lmls eval --split val), and the test starts report the choice"
        )
    if any("distance_trace" not in r or "solved_trace" not in r for r in records):
        raise ConfigError(f"{file}: its records have no distance_trace (made before lmls recorded it); run it again")
    if all(all(d is None for d in r["distance_trace"]) for r in records):
        raise ConfigError(f"{file}: the {info.get('controller')!r} controller reports no distance d(i_t, i_g)")
    planner = info.get("config", {}).get("planner", {})
    ran_with = StopTest.of_record(planner) if isinstance(planner, dict) else StopTest()
    if not ran_with.never:
        raise ConfigError(
            f"{file}: evaluated with a stop ({ran_with.options()}); a stopped episode does not say what came after, "
            "so sweep an evaluation without one"
        )
    return Evaluation(file.parent, records), info


def candidate_tests(distances: np.ndarray, families: Sequence[str], thresholds: int = 100) -> list[StopTest]:
    """No stop, then each family's tests: lambdas at quantiles of `distances`, patience and rise with no lambda
    and with a coarser grid of lambdas."""
    fine = [float(v) for v in np.unique(np.quantile(distances, np.linspace(0.0, 1.0, thresholds)))]
    coarse: list[float | None] = [None]
    coarse += [float(v) for v in np.unique(np.quantile(distances, np.linspace(0.0, 1.0, max(1, thresholds // 5))))]
    tests = [StopTest()]
    if "threshold" in families:
        tests += [StopTest(distance=v) for v in fine]
    if "patience" in families:
        tests += [StopTest(distance=v, patience=k) for k in PATIENCES for v in coarse]
    if "rise" in families:
        tests += [StopTest(distance=v, rise=r) for r in RISES for v in coarse]
    return tests


def sweep_stop(
    evaluations: Sequence[Evaluation], task: str, families: Sequence[str] = FAMILIES, thresholds: int = 100
) -> StopSweep:
    """success_end of every evaluation under no stop and under each candidate test."""
    distances = np.array(
        [d for e in evaluations for r in e.records for d in r["distance_trace"] if d is not None], dtype=np.float64
    )
    tests = candidate_tests(distances, families, thresholds)
    successes, mean_steps = [], []
    for test in tests:
        outcomes = [[outcome_with_stop(r, test) for r in e.records] for e in evaluations]
        successes.append([sum(solved for solved, _ in o) for o in outcomes])
        mean_steps.append(float(np.mean([steps for o in outcomes for _, steps in o])))
    return StopSweep(
        task, [str(e.path) for e in evaluations], [len(e.records) for e in evaluations], tests, successes, mean_steps
    )


def choose_stop(sweep: StopSweep) -> StopSweep:
    """Picks the test with the highest mean success rate over the evaluations; of equals, the first tried: no
    stop, then thresholds from the smallest lambda (the one that ends fewest episodes early), then patience,
    then rise."""
    rates = [sweep.rate(j) for j in range(len(sweep.tests))]
    sweep.chosen = sweep.tests[int(np.argmax(rates))]
    off, best = rates[0], max(rates)
    if sweep.chosen.never:
        sweep.reason = f"no stop test beats running to the step limit ({100 * off:.1f}% solved at the end)"
    else:
        sweep.reason = f"{100 * best:.1f}% of val episodes end solved, against {100 * off:.1f}% without a stop"
    return sweep


def cross_fit(
    evaluations: Sequence[Evaluation], task: str, folds: int, families: Sequence[str] = FAMILIES, thresholds: int = 100
) -> dict:
    """Each fold of the starts (start j in fold j mod `folds`) scored under the stop test chosen on the other
    folds' starts of every evaluation: each evaluation's held-out successes and per-start outcomes, the same
    starts' outcomes without a stop, the test each fold used, and their paired difference (the same runs, a
    95% interval resampling runs and starts)."""
    from lmls.evaluation.statistics import paired_difference

    seeds = [[r.get("seed") for r in e.records] for e in evaluations]
    if any(s != seeds[0] for s in seeds):
        raise ConfigError("cross-fitting pairs the evaluations' starts: give evaluations of the same starts")
    n = len(seeds[0])
    if n < folds:
        raise ConfigError(f"{folds} folds need at least {folds} episodes per evaluation, got {n}")
    stopped = np.zeros((len(evaluations), n), dtype=np.int64)
    chosen = []
    for fold in range(folds):
        fit = [j for j in range(n) if j % folds != fold]
        sweep = choose_stop(
            sweep_stop(
                [Evaluation(e.path, [e.records[j] for j in fit]) for e in evaluations], task, families, thresholds
            )
        )
        chosen.append(sweep.chosen.as_dict())
        for i, e in enumerate(evaluations):
            for j in range(fold, n, folds):
                stopped[i, j] = outcome_with_stop(e.records[j], sweep.chosen)[0]
    unstopped = np.array([[int(r["success_end"]) for r in e.records] for e in evaluations])
    difference = paired_difference(stopped, unstopped, same_runs=True)
    return {
        "folds": folds,
        "rule": "start j is scored under the test chosen on the starts of the other folds (j mod folds)",
        "chosen_per_fold": chosen,
        "successes": stopped.sum(1).tolist(),
        "successes_without_stop": unstopped.sum(1).tolist(),
        "difference": difference.estimate,
        "ci95": difference.as_list(),
        "outcomes": stopped.tolist(),
    }


def run_stop_rule(config: StopRuleConfig) -> StopSweep:
    """`lmls stop-rule`: reads the evaluations, sweeps the stop tests, chooses, optionally writes the sweep."""
    read = [read_evaluation(Path(p)) for p in config.evaluations]
    tasks = {info.get("task") for _, info in read}
    if len(tasks) > 1:
        raise ConfigError(f"evaluations of different tasks ({', '.join(sorted(map(str, tasks)))}): one task at a time")
    goals = {info.get("goal") for _, info in read}
    if len(goals) > 1:
        raise ConfigError(f"evaluations with different goal images ({', '.join(sorted(map(str, goals)))})")
    evaluations = [e for e, _ in read]
    task = str(tasks.pop())
    sweep = choose_stop(sweep_stop(evaluations, task, config.families, config.thresholds))
    if config.cross_fit and min(sweep.episodes) >= config.cross_fit:  # else too few starts to deal into folds
        sweep.held_out = cross_fit(evaluations, task, config.cross_fit, config.families, config.thresholds)
    if config.out is not None:
        write_text(config.out, json.dumps(sweep.as_record(), indent=2) + "\n")
    return sweep


def sweep_table(sweep: StopSweep, rows: int = 8) -> list[str]:
    """Lines for the terminal: no stop, evenly spaced thresholds, the best test of each family, the choice."""
    rates = [sweep.rate(j) for j in range(len(sweep.tests))]
    thresholds = [j for j, t in enumerate(sweep.tests) if _family(t) == "distance"]
    picks = {0, sweep.best}
    if thresholds:
        picks |= {thresholds[int(i)] for i in np.linspace(0, len(thresholds) - 1, min(rows, len(thresholds)))}
    for family in ("distance", "patience", "rise"):
        members = [j for j, t in enumerate(sweep.tests) if _family(t) == family]
        if members:
            picks.add(max(members, key=lambda j: (rates[j], -j)))
    lines = [
        "  stop test                                                   solved at the end    mean rate   mean steps"
    ]
    for j in sorted(picks):
        counts = ", ".join(f"{k}/{n}" for k, n in zip(sweep.successes[j], sweep.episodes, strict=True))
        mark = "  <- chosen" if j == sweep.best else ""
        lines.append(
            f"  {sweep.tests[j].options():<58}  {counts:<20} {100 * rates[j]:6.1f}%   {sweep.mean_steps[j]:8.1f}{mark}"
        )
    return lines


def _family(test: StopTest) -> str:
    if test.never:
        return "none"
    return "rise" if test.rise is not None else "patience" if test.patience is not None else "distance"
