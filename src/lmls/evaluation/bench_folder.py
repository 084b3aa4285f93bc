"""A bench results folder's identity: what its runs were made with, so results are never mixed.

`bench_config.json` records the folder's `protocol_version` and every setting
that changes what a cell measures: the bench's options (not the filters that
only choose which cells run, nor where and how it reports), the expert
revision of each simulated task, and `lmls eval`'s defaults for the starts,
planner, IBC inference and executor (`evaluation.*`). A later invocation with
other settings is refused with a message naming them. A folder of an earlier
protocol version is refused too, until `lmls bench SUITE --migrate` converts
it once (`MIGRATIONS`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lmls.atomic import write_text
from lmls.config_io import read_json
from lmls.errors import ConfigError
from lmls.file_lock import locked

__all__ = [
    "ADDED_OPTIONS",
    "MIGRATIONS",
    "PROTOCOL_VERSION",
    "RUN_MIGRATIONS",
    "check_folder",
    "evaluation_protocol",
    "migrate_folder",
]

PROTOCOL_VERSION = 4
"""The version of bench_config.json this lmls writes."""

_PER_CELL = (
    *("checkpoint", "task", "episodes", "max_steps", "controller"),  # the cell's
    *("split", "goal", "goal_offset"),  # the bench's own options (its identity holds them)
    *("out", "videos", "video_fps", "progress", "workers", "trace", "agreement", "held_out", "rerun"),  # reports
    "rerun_episodes",
)
"""EvalConfig fields a cell sets itself or that only change what is reported; the rest are the protocol."""


_ADDED_SETTINGS = {
    "planner.stop_patience": None,
    "planner.stop_rise": None,
    "oracle_distance": 0,
    "true_dynamics": 0,
    "planner.horizon_cost": "sum",  # the protocol's horizon is 1, where sum and final are the same plan
    "planner.gripper_patience": 1,
}
"""lmls eval settings added within this protocol version -> the value that does what evaluations did before
them. At that value they are left out of the protocol, so earlier evaluations and folders stay valid."""


def evaluation_protocol() -> dict[str, Any]:
    """How `lmls eval` runs every cell beyond its episodes and steps: its defaults for the starts' base seed, the
    planner, IBC's inference and the executor, flattened (planner.grid, ...). They enter each evaluation's cache
    key and the folder's identity, so evaluations under other defaults are neither reused nor mixed."""
    from lmls.config_io import config_to_dict, flatten
    from lmls.evaluation.config import EvalConfig

    defaults = config_to_dict(EvalConfig(checkpoint=Path(".")))
    protocol = flatten({k: v for k, v in defaults.items() if k not in _PER_CELL})
    protocol = {k: v for k, v in protocol.items() if k not in _ADDED_SETTINGS or v != _ADDED_SETTINGS[k]}
    return _legacy_encoder(protocol)


def _legacy_encoder(protocol: dict[str, Any]) -> dict[str, Any]:
    """planner.encoder's two first paths under the name they had (planner.optimize_encoder: traced True, eager
    False), so that folders and evaluations made before the other paths existed stay valid."""
    protocol = dict(protocol)
    if protocol.get("planner.encoder") in ("traced", "eager"):
        protocol["planner.optimize_encoder"] = protocol.pop("planner.encoder") == "traced"
    return protocol


# Version 1 (no protocol_version field) left out settings whose values its runs all shared: the paper's push on
# Meta-World's expert and the stock camera where push_task and tilt are missing, no expert revisions, and the
# evaluation protocol below where the evaluation.* keys are missing.
_VERSION_1 = {"push_task": "push", "tilt": 0.0, "task_revisions": {}} | {
    f"evaluation.{key}": value
    for key, value in {
        "seed": 1000,
        "planner.candidates": None,
        "planner.stop_distance": None,
        "planner.gripper_threshold": 0.5,
        "planner.step_size": None,
        "planner.candidate_seed": 0,
        "planner.horizon": 1,
        "planner.sequences": 1024,
        "planner.optimize_encoder": True,
        "planner.grid": None,
        "planner.grid_extent": None,
        "planner.neighbours": 16,
        "policy.ibc_inference": "dfo",
        "policy.dfo_samples": 16384,
        "policy.dfo_iterations": 3,
        "policy.dfo_noise": 0.33,
        "policy.dfo_shrink": 0.5,
        "policy.dfo_seed": 0,
        "oracle_gripper": False,
        "executor": "servo",
        "substeps": 8,
        "tolerance": 0.002,
        "gripper_steps": 0,
    }.items()
}


def _from_version_1(saved: dict) -> dict:
    return saved | {k: v for k, v in _VERSION_1.items() if k not in saved} | {"protocol_version": 2}


# Version 2 evaluated on one stream of starts (base seed 1000, now the val split) with the scripted expert's own
# end view as the goal (now `replica`), and its runs' `successes` counted success at any step (now success_any;
# success_end was not recorded).
def _from_version_2(saved: dict) -> dict:
    saved = {k: v for k, v in saved.items() if k != "evaluation.seed"}
    return saved | {"split": "val", "goal": "replica", "goal_offset": [1.0, 2.0], "protocol_version": 3}


def _runs_from_version_2(runs: list[dict]) -> list[dict]:
    renamed = []
    for run in runs:
        run = dict(run)
        if "successes" in run:
            run["success_any"] = run.pop("successes")
        renamed.append(run | {"eval_split": "val", "eval_goal": "replica"})
    return renamed


# Version 3 reported a --split val --stop-rule val run by evaluating the val starts again under the stop test
# chosen on them (in-sample); version 4 scores each val start under the test chosen on the other half of them.
# The settings are the same. The runs so reported are dropped: the next invocation of the same command scores
# them again from their cached training and val evaluation, without a rollout.
def _from_version_3(saved: dict) -> dict:
    return saved | {"protocol_version": 4}


def _runs_from_version_3(runs: list[dict]) -> list[dict]:
    return [run for run in runs if not (run.get("eval_split") == "val" and "stop_rule" in run)]


MIGRATIONS: dict[int, Callable[[dict], dict]] = {1: _from_version_1, 2: _from_version_2, 3: _from_version_3}
"""version -> the function that turns a bench_config.json of that version into the next version's."""
RUN_MIGRATIONS: dict[int, Callable[[list[dict]], list[dict]]] = {2: _runs_from_version_2, 3: _runs_from_version_3}
"""version -> the function that turns results.json's runs of that version into the next version's (versions
missing here kept their runs' layout)."""


def _version(saved: dict) -> int:
    return int(saved.get("protocol_version", 1))


def check_folder(out: Path, identity: dict[str, Any], write: bool = True) -> None:
    """Refuses a folder made with another identity or protocol version; saves this one's unless only checking.
    A refused folder is left as it was (no lock file is made to refuse it)."""
    saved_file = out / "bench_config.json"
    identity = {"protocol_version": PROTOCOL_VERSION, **identity}
    if saved_file.exists():
        _refuse_other(saved_file, identity)
    if not write:
        return
    out.mkdir(parents=True, exist_ok=True)
    with locked(out / ".lock"):  # another invocation filling the folder may have written the file meanwhile
        if saved_file.exists():
            _refuse_other(saved_file, identity)
        write_text(saved_file, json.dumps(identity, indent=2) + "\n")


ADDED_OPTIONS = {
    "stop_rule": "none",
    "approach_offset": 0.0,
    "demonstrators": "expert",
    "gripper_patience": 1,
    "checkpoint": "best",
}
"""Options added within this protocol version -> the value every run before them had (a folder that predates
one holds runs made with that value)."""


def _refuse_other(saved_file: Path, identity: dict[str, Any]) -> None:
    saved = read_json(saved_file, ConfigError, fix="restore it from a copy or pass --out to start a new folder")
    saved = {k: v for k, v in ADDED_OPTIONS.items() if k not in saved} | saved
    if _version(saved) != PROTOCOL_VERSION:
        raise ConfigError(
            f"{saved_file}: results of protocol version {_version(saved)}, and this lmls writes version "
            f"{PROTOCOL_VERSION}; run the same command with --migrate once to convert the folder"
        )
    different = sorted(k for k in identity if saved.get(k) != identity.get(k))
    if different:
        was = ", ".join(f"{k}={saved.get(k)!r} (now {identity.get(k)!r})" for k in different)
        fix = "pass those values to add to them, or --out to write a new results folder"
        if any(k.startswith("evaluation.") for k in different):
            fix = "evaluation.* are lmls eval's defaults, which differ in this version: --out starts a new folder"
        raise ConfigError(f"{saved_file}: these results were made with {was}; {fix} (results are never mixed)")


def migrate_folder(out: Path, aggregate: Callable[[list[dict]], dict] | None = None) -> str:
    """Converts `out`/bench_config.json (and results.json's runs) to this protocol version, one version at a
    time; `aggregate` turns the converted runs into the record's new aggregate fields. Says what it did."""
    saved_file = out / "bench_config.json"
    if not saved_file.is_file():
        raise ConfigError(f"{saved_file}: no such file, so there is no results folder to migrate")
    results_file = out / "results.json"
    with locked(out / ".lock"):
        saved = read_json(saved_file, ConfigError)
        record = read_json(results_file, ConfigError) if results_file.is_file() else None
        start = _version(saved)
        before = len(record["runs"]) if record is not None else 0
        if start > PROTOCOL_VERSION:
            raise ConfigError(f"{saved_file}: protocol version {start} is newer than this lmls ({PROTOCOL_VERSION})")
        while _version(saved) < PROTOCOL_VERSION:
            version = _version(saved)
            saved = MIGRATIONS[version](saved)
            if record is not None and version in RUN_MIGRATIONS:
                record["runs"] = RUN_MIGRATIONS[version](record["runs"])
        if record is not None and start < PROTOCOL_VERSION:
            if aggregate is not None:
                record |= aggregate(record["runs"])
            _write(results_file, record)
        _write(saved_file, saved)
    if start == PROTOCOL_VERSION:
        return f"{saved_file}: already protocol version {PROTOCOL_VERSION}; nothing to migrate"
    dropped = before - len(record["runs"]) if record is not None else 0
    again = f"; {dropped} runs it cannot convert were dropped, and the same command makes them again" if dropped else ""
    return f"{saved_file}: migrated from protocol version {start} to {PROTOCOL_VERSION}{again}"


def _write(path: Path, record: dict) -> None:
    """Replaces `path` with `record` as JSON in one rename, so an interrupted migration leaves the old file."""
    write_text(path, json.dumps(record, indent=2) + "\n")
