"""`lmls bench SUITE`: the paper's comparisons, regenerated end to end with honest statistics.

A suite is a list of cells (method x task x demos x representation x seed).
Each cell collects its demonstrations, trains its method and evaluates it on
the same held-out starts (base seed 1000) and goal images as every other
method of the same task, so differences are the methods'. Every stage is
cached under `--work` (shared by all suites) and skipped when finished, so an
interrupted bench resumes; `results/<suite>/` gets results.json (every run
and the pooled aggregates, wall time and memory), tables.md in the layout of
the paper's tables, and PNG plots. A results folder made with another
configuration (or evaluated under other `lmls eval` defaults) is refused
rather than mixed.

Suites: table1 (all methods x push, pick-place, door-open, dial-turn),
scaling (50-600 demos on push and pick-place for LMLS, BC, IBC), ablation
(no dynamics loss; distance only, the no-dynamics run planned without F; a
random-init trunk instead of the pre-trained one), multimodal (obstacle-push:
LMLS, BC, IQL) and smoke (a tiny version of all of them).

The paper's push runs on --push-task (default push-correct: an expert of ours
that slides onto the puck, which Meta-World's push expert does not teach), and
every cell's wrist camera is pitched --tilt degrees forward (default 15), both
measured in docs/LEARNING.md.

Representation: `pretrain` gives each task a trunk made by `lmls pretrain` on
demonstrations of the *other* paper tasks only (cached per task), so no cell
sees its own task before training; `random` is the random-init trunk; `file`
uses --weights/--weights-path (e.g. the user's R3M) for every cell.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import platform
import resource
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from lmls.config_io import config_to_dict
from lmls.errors import ConfigError
from lmls.evaluation.statistics import wilson_interval
from lmls.file_lock import locked
from lmls.models.config import EncoderConfig, TrunkWeights
from lmls.registry import Registry
from lmls.training.config import (
    AugmentConfig,
    BCConfig,
    GoalMode,
    IBCConfig,
    IQLConfig,
    LMLSConfig,
    LossConfig,
    OptimConfig,
    PretrainConfig,
    RunConfig,
    SamplerConfig,
)

log = logging.getLogger(__name__)

__all__ = ["SUITES", "BenchConfig", "Cell", "run_bench", "run_key", "select_cells", "sim_task"]

PAPER_TASKS = ("push", "pick-place", "door-open", "dial-turn")
# Tasks too close to another to pre-train on it: the obstacle push is a push.
RELATED = {"obstacle-push": "push"}
METHODS = ("lmls", "lmls-nodyn", "distance-only", "bc", "ibc", "iql", "random")
# Methods that evaluate another method's run with their own controller (the rest use the run's own).
RUN_OF = {"random": "lmls", "distance-only": "lmls-nodyn"}  # random actions draw from the LMLS run's candidates
CONTROLLER_OF = {"random": "random", "distance-only": "neighbours"}


@dataclass
class BenchConfig:
    """Regenerate the paper's comparisons: a named suite of collect -> train -> evaluate cells."""

    suite: Annotated[str, tyro.conf.Positional]
    """Suite: table1, scaling, ablation, multimodal or smoke."""
    out: Path | None = None
    """Results folder (default results/<suite>)."""
    work: Path = Path("runs/bench")
    """Datasets, trunks, runs and evaluations, shared by all suites (finished stages are reused)."""
    seeds: int | None = None
    """Training seeds per cell (default: 3; smoke 1)."""
    episodes: int | None = None
    """Evaluation episodes per run (default: 50; smoke 2)."""
    max_steps: int | None = None
    """Controller steps per evaluation episode (default: 150; smoke 4)."""
    image_size: int | None = None
    """Wrist-camera resolution of the demonstrations (default: 128; smoke 32)."""
    push_task: str = "push-correct"
    """The lmls task behind the paper's push: push-correct (an expert of ours that slides onto the puck; LMLS
    57% against 18% on Meta-World's, docs/LEARNING.md) or push (Meta-World's scripted expert)."""
    tilt: float = 15.0
    """Wrist camera pitched forward, degrees, in every cell's demonstrations and evaluation (0: Meta-World's;
    15 lifted LMLS on push-correct from 57% to 81%)."""
    stride: int = 2
    """Frame sub-sampling for every method."""
    pool_grid: int = 4
    """Trunk feature grid for every method (4: measured best for a frozen trunk on a CPU)."""
    representation: str = "pretrain"
    """pretrain (lmls pretrain on the other paper tasks, per task), random, or file (--weights-path)."""
    weights: TrunkWeights = TrunkWeights.R3M
    """representation file: the kind of --weights-path (r3m, torchvision or lmls)."""
    weights_path: Path | None = None
    """representation file: the local weights every cell uses."""
    pretrain_demos: int | None = None
    """Demonstrations of each other task for the pre-trained trunk (default: 100; smoke 1)."""
    pretrain_steps: int | None = None
    """lmls pretrain steps per trunk (default: 300, about 26 min on two CPU cores; smoke 2)."""
    lmls_epochs: int | None = None
    """LMLS epochs (default: 30 with cached frozen features; the paper's 500 is a GPU schedule)."""
    bc_epochs: int | None = None
    """BC epochs (default: 200, the paper's)."""
    ibc_epochs: int | None = None
    """IBC epochs (default: 100; paper: 500)."""
    ibc_negatives: int = 1024
    """IBC counter-examples per batch (paper: 4096 per sample)."""
    iql_steps: int | None = None
    """IQL gradient steps (default: 20000; paper: 500k, ~2.5 h on two CPU cores)."""
    negatives: int = 256
    """LMLS InfoNCE negatives."""
    temperature: float = 0.1
    """InfoNCE temperature of LMLS and IBC (the prototype needed 0.1; 1 is raw cosines)."""
    tasks: tuple[str, ...] = ()
    """Run only the suite's cells on these tasks (default: all); finished cells of the folder are kept."""
    methods: tuple[str, ...] = ()
    """Run only the suite's cells of these methods (default: all)."""
    demos: tuple[int, ...] = ()
    """Run only the suite's cells with these demonstration counts (default: all)."""
    representations: tuple[str, ...] = ()
    """Run only the suite's cells with these trunks (pretrain, random, file; default: all)."""
    train_seeds: tuple[int, ...] = ()
    """Run only these training seeds, each below --seeds (default: all; one seed per core or machine)."""
    redo: bool = False
    """Recompute the chosen cells that the results folder already records (default: keep and skip them, so a
    committed results folder in a fresh clone resumes where it stopped, without the --work cache)."""
    workers: int | None = None
    """Evaluation processes (default: 2; smoke 1, whose two 4-step episodes take less than starting a process)."""
    progress: bool = True
    """Show progress bars."""
    plan: bool = False
    """List the chosen cells the results folder does not record yet, each with a time estimated from the folder's
    recorded runs of its method, and exit without running anything."""

    def __post_init__(self) -> None:
        SUITES.get(self.suite)
        if self.representation not in ("pretrain", "random", "file"):
            raise ConfigError(f"representation must be pretrain, random or file, got {self.representation!r}")
        if self.representation == "file" and self.weights_path is None:
            raise ConfigError("representation file needs --weights-path (and --weights r3m|torchvision|lmls)")
        self.weights = TrunkWeights(self.weights)
        from lmls.sources.metaworld_tasks import TASKS

        if TASKS.get(self.push_task).env_name != "push-v3":
            pushes = [n for n in TASKS.names() if TASKS.get(n).env_name == "push-v3"]
            raise ConfigError(f"push_task must be a push-v3 task ({', '.join(pushes)}), got {self.push_task!r}")


@dataclass(frozen=True)
class Cell:
    """One run of a suite: a method trained and evaluated on one task's demonstrations."""

    method: str
    task: str
    demos: int
    representation: str
    seed: int

    @property
    def group(self) -> tuple[str, str, int, str]:
        """Runs that differ only in seed are pooled."""
        return self.method, self.task, self.demos, self.representation


@dataclass(frozen=True)
class Suite:
    """What a suite runs and the settings it defaults to."""

    cells: Callable[[BenchConfig], list[Cell]]
    defaults: dict[str, Any] = field(default_factory=dict)


def _grid(methods: tuple[str, ...], tasks: tuple[str, ...], demos: tuple[int, ...], representation: str, seeds: int):
    return [Cell(m, t, d, representation, s) for t in tasks for d in demos for m in methods for s in range(seeds)]


def _table1(c: BenchConfig) -> list[Cell]:
    return _grid(("lmls", "bc", "ibc", "iql", "random"), PAPER_TASKS, (100,), c.representation, c.seeds)


def _scaling(c: BenchConfig) -> list[Cell]:
    return _grid(("lmls", "bc", "ibc"), ("push", "pick-place"), (50, 100, 200, 400, 600), c.representation, c.seeds)


def _ablation(c: BenchConfig) -> list[Cell]:
    cells = _grid(("lmls", "lmls-nodyn", "distance-only"), PAPER_TASKS, (100,), c.representation, c.seeds)
    if c.representation != "random":
        cells += _grid(("lmls",), PAPER_TASKS, (100,), "random", c.seeds)
    return cells


def _multimodal(c: BenchConfig) -> list[Cell]:
    return _grid(("lmls", "bc", "iql", "random"), ("obstacle-push",), (100,), c.representation, c.seeds)


def _smoke(c: BenchConfig) -> list[Cell]:
    return (
        _grid(("lmls", "bc", "ibc", "iql"), ("push",), (4,), c.representation, c.seeds)
        + _grid(("lmls-nodyn", "distance-only"), ("push",), (4,), c.representation, c.seeds)
        + _grid(("lmls",), ("push",), (4,), "random", c.seeds)
        + _grid(("lmls", "bc"), ("obstacle-push",), (2,), c.representation, c.seeds)
    )


_FULL = {
    "seeds": 3,
    "episodes": 50,
    "max_steps": 150,
    "image_size": 128,
    "pretrain_demos": 100,
    "pretrain_steps": 300,
    "lmls_epochs": 30,
    "bc_epochs": 200,
    "ibc_epochs": 100,
    "iql_steps": 20_000,
    "workers": 2,
}
SUITES: Registry[Suite] = Registry("suite")
SUITES.add("table1", Suite(_table1, _FULL))
SUITES.add("scaling", Suite(_scaling, _FULL))
SUITES.add("ablation", Suite(_ablation, _FULL))
SUITES.add("multimodal", Suite(_multimodal, _FULL))
SUITES.add(
    "smoke",
    Suite(
        _smoke,
        {
            "seeds": 1,
            "episodes": 2,
            "max_steps": 4,
            "image_size": 32,
            "pretrain_demos": 1,
            "pretrain_steps": 2,
            "lmls_epochs": 2,
            "bc_epochs": 2,
            "ibc_epochs": 2,
            "iql_steps": 20,
            "workers": 1,
        },
    ),
)


def resolve(config: BenchConfig) -> BenchConfig:
    """The config with every unset field taken from the suite's defaults."""
    defaults = SUITES.get(config.suite).defaults
    return replace(config, **{k: v for k, v in defaults.items() if getattr(config, k) is None})


# --- stages ---------------------------------------------------------------------------------------------------


def _digest(value: object) -> str:
    return hashlib.sha1(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:8]


def _file_digest(path: Path) -> str:
    """The first 16 hex digits of the file's SHA-1: a rebuilt trunk is the same file if these are."""
    return hashlib.sha1(path.read_bytes()).hexdigest()[:16]


def _tilt_tag(config: BenchConfig) -> str:
    return f"-tilt{config.tilt:g}" if config.tilt else ""


def sim_task(config: BenchConfig, task: str) -> str:
    """The registered task a suite's task runs on: the paper's push is --push-task, the others themselves."""
    return config.push_task if task == "push" else task


def _dataset(config: BenchConfig, task: str, demos: int) -> Path:
    from lmls.sources.collect import CollectConfig, collect
    from lmls.sources.metaworld_tasks import TASKS
    from lmls.sources.sim_camera import SimCameraConfig

    task = sim_task(config, task)
    revision = TASKS.get(task).revision
    tag = _tilt_tag(config) + (f"-r{revision}" if revision else "")  # a new revision of the experts: new data
    out = config.work / "data" / f"{task}-{demos}-{config.image_size}px{tag}"
    if not (out / "meta" / "info.json").is_file():
        collect(
            CollectConfig(
                task=task,
                episodes=demos,
                out=out,
                camera=SimCameraConfig(image_size=config.image_size, tilt=config.tilt),
                overwrite=True,
                progress=config.progress,
            )
        )
    return out


def _trunk(config: BenchConfig, cell: Cell) -> tuple[TrunkWeights, Path | None]:
    """The trunk weights of a cell: (kind, local file or None)."""
    if cell.representation == "random":
        return TrunkWeights.RANDOM, None
    if cell.representation == "file":
        return config.weights, config.weights_path
    from lmls.training.pretrain import pretrain

    held_out = {cell.task, RELATED.get(cell.task, cell.task)}
    others = [t for t in PAPER_TASKS if t not in held_out]  # never the cell's own task (or its relative)
    name = "+".join(others) + f"-{config.pretrain_demos}demos-{config.pretrain_steps}steps-{config.image_size}px"
    name += _tilt_tag(config)
    out = config.work / "trunks" / name
    trunk = out / "trunk.safetensors"
    if not trunk.is_file():
        datasets = [_dataset(config, task, int(config.pretrain_demos)) for task in others]
        pretrain(
            PretrainConfig(
                datasets=datasets,
                out=out,
                steps=int(config.pretrain_steps),
                stride=config.stride,
                progress=config.progress,
                augment=AugmentConfig(input_size=min(128, int(config.image_size))),
            )
        )
    return TrunkWeights.LMLS, trunk


def _train(config: BenchConfig, cell: Cell, dataset: Path) -> tuple[Path, int]:
    """Trains the cell's method (or reuses a finished run).

    Returns the checkpoint to evaluate and the epoch the run had reached before this call: 0 for a fresh run,
    an earlier invocation's last epoch for a resumed one (whose `cell_seconds` then covers only the rest).
    """
    weights, path = _trunk(config, cell)
    encoder = EncoderConfig(weights=weights, weights_path=path, pool_grid=config.pool_grid)
    augment = AugmentConfig(input_size=min(128, int(config.image_size)))
    common = {"dataset": dataset, "stride": config.stride, "seed": cell.seed, "progress": config.progress}
    method = RUN_OF.get(cell.method, cell.method)
    trainer = TRAINERS.get(method)
    budget = trainer.budget(config)
    identity = {k: v for k, v in common.items() if k != "progress"}  # what the run is, not how it reports
    settings = {"method": method, "encoder": asdict(encoder), "augment": asdict(augment), **identity, **budget}
    out = config.work / "runs" / f"{dataset.name}-{method}-s{cell.seed}-{_digest(settings)}"
    from lmls.training.checkpoint import last_checkpoint

    last = last_checkpoint(out) / "config.json"
    # epoch-based runs resume to their budget; a step-based (IQL) run is finished once it has a checkpoint
    reached = int(json.loads(last.read_text())["epoch"]) if last.is_file() else 0
    if not (last.is_file() and reached >= budget.get("epochs", 0)):
        run = RunConfig(out=out, encoder=encoder, augment=augment, **common)
        trainer.train(config, settings, run)
    best = out / "checkpoints" / "best"
    return (best if (best / "config.json").is_file() else out / "checkpoints" / "last"), reached


def _train_lmls(config: BenchConfig, s: dict, run: RunConfig) -> None:
    from lmls.training.trainer import train

    loss = LossConfig(temperature=config.temperature, dynamics_weight=0.0 if s["method"] == "lmls-nodyn" else 1.0)
    sampler = SamplerConfig(negatives=config.negatives)
    run = replace(run, goal=GoalMode.LATER)
    train(LMLSConfig(run=run, optim=OptimConfig(epochs=s["epochs"]), loss=loss, sampler=sampler))


def _train_bc(config: BenchConfig, s: dict, run: RunConfig) -> None:
    from lmls.training.policy_trainer import train_policy

    train_policy(BCConfig(run=replace(run, goal=GoalMode.LATER), optim=OptimConfig(epochs=s["epochs"])))


def _train_ibc(config: BenchConfig, s: dict, run: RunConfig) -> None:
    from lmls.training.policy_trainer import train_policy

    train_policy(
        IBCConfig(
            run=replace(run, goal=GoalMode.LATER),
            optim=OptimConfig(epochs=s["epochs"]),
            negatives=s["negatives"],
            temperature=s["temperature"],
        )
    )


def _train_iql(config: BenchConfig, s: dict, run: RunConfig) -> None:
    import shutil

    from lmls.training.iql import train_iql

    shutil.rmtree(run.out, ignore_errors=True)  # an unfinished IQL run has no resumable state
    train_iql(IQLConfig(run=run, steps=s["steps"]))


@dataclass(frozen=True)
class BenchMethod:
    """How the bench trains one method: its budget from the bench config, and the training call."""

    budget: Callable[[BenchConfig], dict[str, Any]]
    """The settings that size the run (they enter the run's folder name, so a new budget is a new run)."""
    train: Callable[..., None]
    """(bench config, settings, run config) -> None; trains into the run config's folder."""


def _lmls_budget(c: BenchConfig) -> dict[str, Any]:
    return {"epochs": c.lmls_epochs, "negatives": c.negatives, "temperature": c.temperature}


TRAINERS: Registry[BenchMethod] = Registry("bench method")
TRAINERS.add("lmls", BenchMethod(_lmls_budget, _train_lmls))
TRAINERS.add("lmls-nodyn", BenchMethod(_lmls_budget, _train_lmls))
TRAINERS.add("bc", BenchMethod(lambda c: {"epochs": c.bc_epochs}, _train_bc))
TRAINERS.add(
    "ibc",
    BenchMethod(
        lambda c: {"epochs": c.ibc_epochs, "negatives": c.ibc_negatives, "temperature": c.temperature}, _train_ibc
    ),
)
TRAINERS.add("iql", BenchMethod(lambda c: {"steps": c.iql_steps}, _train_iql))


def _evaluate(config: BenchConfig, cell: Cell, checkpoint: Path) -> dict:
    from lmls.evaluation.config import EvalConfig
    from lmls.evaluation.rollout import evaluate

    controller = CONTROLLER_OF.get(cell.method)  # None: the checkpoint's own
    settings = {"episodes": config.episodes, "max_steps": config.max_steps, "checkpoint": str(checkpoint)}
    protocol = evaluation_protocol()
    if protocol != _EVALUATED_BEFORE:  # the protocol every cached evaluation so far ran with keeps its old key
        settings |= {"protocol": protocol}
    task = sim_task(config, cell.task)
    out = (
        config.work / "evals" / f"{task}-{cell.demos}-{cell.method}-{cell.representation}-s{cell.seed}-"
        f"{_digest(settings)}"
    )
    if not (out / "eval_info.json").is_file():
        evaluate(
            EvalConfig(
                checkpoint=checkpoint,  # the camera (with its tilt) is the one the checkpoint's data was collected with
                task=task,
                episodes=int(config.episodes),
                max_steps=int(config.max_steps),
                controller=controller,
                out=out,
                videos=1,
                workers=config.workers,
                progress=config.progress,
            )
        )
    return json.loads((out / "eval_info.json").read_text()) | {"eval_dir": str(out)}


# --- the whole suite --------------------------------------------------------------------------------------------

# Fields that make a different experiment (a results folder holds one); the cell filters only choose what to run.
_FILTERS = {
    "tasks": "task",
    "methods": "method",
    "demos": "demos",
    "representations": "representation",
    "train_seeds": "seed",
}  # option -> the Cell field it filters
# How the suite runs, not what it measures (seeds: how many of each cell's seeds to run; runs are keyed by seed).
_HOW = ("out", "work", "seeds", "redo", "workers", "progress", "plan")
_IDENTITY = [f for f in BenchConfig.__dataclass_fields__ if f not in (*_HOW, *_FILTERS)]
# EvalConfig fields a cell sets itself or that only change what is reported; the rest are the evaluation protocol.
_PER_CELL = (
    *("checkpoint", "task", "episodes", "max_steps", "controller"),  # the cell's
    *("out", "videos", "video_fps", "progress", "workers", "trace"),  # where and how it reports
)
# The protocol the folders saved before it was recorded were evaluated with: read from the eval_info.json of all
# 129 runs of results/{table1,ablation,multimodal,scaling} (the planner's `neighbours` came with the only
# controller that reads it). The archived v1/v2 folders' evaluations are gone; in git these defaults are unchanged
# since the servo executor became the default (2026-12-14), but for an off-by-default stall escape, since removed.
_EVALUATED_BEFORE = {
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
}
# What a folder saved before a field existed was made with (it is compared as if it had saved these).
_BEFORE = {"push_task": "push", "tilt": 0.0, "task_revisions": {}} | {
    f"evaluation.{k}": v for k, v in _EVALUATED_BEFORE.items()
}


def evaluation_protocol() -> dict[str, Any]:
    """How `lmls eval` runs every cell beyond its episodes and steps: its defaults for the starts' base seed, the
    planner, IBC's inference and the executor, flattened (planner.grid, ...). They enter each evaluation's cache
    key and the folder's identity, so evaluations under other defaults are neither reused nor mixed."""
    from lmls.evaluation.config import EvalConfig

    def flat(value: dict, prefix: str = "") -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in value.items():
            out |= flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v}
        return out

    defaults = config_to_dict(EvalConfig(checkpoint=Path(".")))
    return flat({k: v for k, v in defaults.items() if k not in _PER_CELL})


def select_cells(config: BenchConfig) -> list[Cell]:
    """The suite's cells that pass --tasks, --methods and --demos; a filter naming nothing in the suite is refused."""
    cells = SUITES.get(config.suite).cells(config)
    for name, field_name in _FILTERS.items():
        wanted = getattr(config, name)
        offered = list(dict.fromkeys(getattr(c, field_name) for c in cells))
        unknown = [w for w in wanted if w not in offered]
        if unknown:
            within = f" with --seeds {config.seeds}" if field_name == "seed" else ""
            raise ConfigError(
                f"--{name.replace('_', '-')} {' '.join(map(str, unknown))}: not in suite {config.suite}{within}; "
                f"its {name.replace('_', ' ')} are {', '.join(map(str, offered))}"
            )
        if wanted:
            cells = [c for c in cells if getattr(c, field_name) in wanted]
    return cells


def task_revisions(config: BenchConfig) -> dict[str, int]:
    """The expert revision of each of the suite's simulated tasks that has one (a folder holds one revision)."""
    from lmls.sources.metaworld_tasks import TASKS

    tasks = dict.fromkeys(sim_task(config, cell.task) for cell in SUITES.get(config.suite).cells(config))
    return {task: TASKS.get(task).revision for task in tasks if TASKS.get(task).revision}


def _check_folder(out: Path, config: BenchConfig, write: bool = True) -> None:
    """Refuses a folder made with another configuration; saves this one's unless only checking (write=False)."""
    if not write and not out.is_dir():
        return  # a folder not made yet holds nothing to refuse
    saved_file = out / "bench_config.json"
    identity = {k: v for k, v in config_to_dict(config).items() if k in _IDENTITY}
    identity["task_revisions"] = task_revisions(config)
    identity |= {f"evaluation.{k}": v for k, v in evaluation_protocol().items()}
    out.mkdir(parents=True, exist_ok=True)
    with locked(out / ".lock"):  # another invocation filling the folder may be writing the file (it read empty once)
        if saved_file.is_file():
            saved = _BEFORE | json.loads(saved_file.read_text())
            different = sorted(k for k in identity if saved.get(k) != identity.get(k))
            if different:
                was = ", ".join(f"{k}={saved.get(k)!r} (now {identity.get(k)!r})" for k in different)
                fix = "pass those values to add to them, or --out to write a new results folder"
                if any(k.startswith("evaluation.") for k in different):
                    fix = (
                        "evaluation.* are lmls eval's defaults, which differ in this version: --out starts a new folder"
                    )
                raise ConfigError(f"{saved_file}: these results were made with {was}; {fix} (results are never mixed)")
        if write:
            saved_file.write_text(json.dumps(identity, indent=2) + "\n")


def _sides(records: list[dict], past: float = 0.1) -> dict[str, int]:
    """How many episodes took the object left (x < -past), right (x > past) or neither way round the wall,
    and how many went round on the side of the expert whose run made the goal image (goal_side)."""
    sides = {"left": 0, "right": 0, "neither": 0, "goal_side": 0}
    for record in records:
        low, high = record["object_x_range"]
        side = "neither" if max(-low, high) < past else "left" if -low > high else "right"
        sides[side] += 1
        sides["goal_side"] += int(side == record.get("expert"))
    return sides


def _aggregate(runs: list[dict]) -> list[dict]:
    groups: dict[tuple, list[dict]] = {}
    for run in runs:
        groups.setdefault((run["method"], run["task"], run["demos"], run["representation"]), []).append(run)
    rows = []
    for (method, task, demos, representation), members in groups.items():
        successes = sum(r["successes"] for r in members)
        episodes = sum(r["episodes"] for r in members)
        low, high = wilson_interval(successes, episodes)
        rates = [r["rate"] for r in members]
        sides = [r["sides"] for r in members if "sides" in r]
        common = [k for k in sides[0] if all(k in s for s in sides)] if sides else []  # older runs lack goal_side
        extra = {"sides": {k: sum(s[k] for s in sides) for k in common}} if sides else {}
        rows.append(
            {
                **extra,
                "method": method,
                "task": task,
                "demos": demos,
                "representation": representation,
                "seeds": sorted(r["seed"] for r in members),
                "episodes": episodes,
                "successes": successes,
                "rate": successes / episodes,
                "ci95": [low, high],
                "seed_rate_mean": float(np.mean(rates)),
                "seed_rate_std": float(np.std(rates)),
            }
        )
    return rows


def run_bench(config: BenchConfig) -> Path:
    """Runs (or resumes) every cell of the suite; writes results.json, tables.md and plots; returns the folder."""
    from lmls.data.inspect import digest
    from lmls.evaluation.bench_report import differing_inputs, write_report

    config = resolve(config)
    cells = select_cells(config)
    out = results_folder(config)
    _check_folder(out, config)
    os.environ.setdefault("MUJOCO_GL", "egl")
    started = time.perf_counter()
    earlier = _earlier(out)
    cells = _to_run(config, cells, earlier.get("runs", []))
    done: list[dict] = []  # the runs this invocation made
    suite_seeds = max(int(config.seeds), SUITES.get(config.suite).defaults["seeds"])
    suite_cells = len(SUITES.get(config.suite).cells(replace(config, seeds=suite_seeds)))
    for cell in cells:
        t0 = time.perf_counter()
        dataset = _dataset(config, cell.task, cell.demos)
        checkpoint, reached = _train(config, cell, dataset)
        _, trunk = _trunk(config, cell)  # built by _train; None for the random-init trunk
        info = _evaluate(config, cell, checkpoint)
        done.append(
            {
                **asdict(cell),
                "episodes": info["episodes"],
                "successes": info["successes"],
                "rate": info["success_rate"],
                "ci95": info["ci95"],
                "eval_base_seed": info["seeds"]["base_seed"],
                "dataset_digest": digest(dataset),  # a re-collected dataset is the same if these are
                **({"trunk_digest": _file_digest(trunk)} if trunk is not None and trunk.is_file() else {}),
                "checkpoint": str(checkpoint),
                "eval_dir": info["eval_dir"],
                "eval_seconds": info["seconds"],
                "cell_seconds": time.perf_counter() - t0,
                "resumed_from_epoch": reached,  # > 0: cell_seconds covers only what this invocation trained
                **({"sides": _sides(info["records"])} if cell.task == "obstacle-push" else {}),
            }
        )
        # Two invocations may fill one folder at once: each adds its runs to the latest record.
        with locked(out / ".lock"):
            latest = _earlier(out)
            mine = {run_key(r) for r in done}  # they replace the folder's runs of the same cells (--redo)
            runs = [r for r in latest.get("runs", []) if run_key(r) not in mine] + done
            record = {
                "suite": config.suite,
                "config": config_to_dict(config),
                "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
                "wall_seconds": latest.get("wall_seconds", 0.0) + time.perf_counter() - started,
                "peak_rss_mb": max(latest.get("peak_rss_mb", 0.0), _peak_rss_mb()),
                "finished_cells": len(runs),
                "suite_cells": suite_cells,
                "runs": runs,
                "aggregates": _aggregate(runs),
            }
            (out / "results.json").write_text(json.dumps(record, indent=2) + "\n")
            write_report(out, record)  # after every cell, so a long suite can be read while it runs
            for line in sorted(set(differing_inputs(runs)) - set(differing_inputs(latest.get("runs", [])))):
                log.warning(
                    "%s: the runs of one group now record different digests, %s (tables.md lists them under "
                    "'Inputs that differ between runs')",
                    out / "results.json",
                    line,
                )
        started = time.perf_counter()  # the next write adds only the time since this one
    if not cells and earlier:
        write_report(out, earlier)  # every chosen cell was recorded: only the report is refreshed
    return out


def plan_bench(config: BenchConfig) -> str:
    """What --plan prints: the chosen cells the folder does not record yet and what each may cost.

    A cell's estimate is the median `cell_seconds` of the folder's recorded runs of the same method and task at
    the recorded demonstration count nearest the cell's (else of the same method on any task), their training
    part scaled by the ratio of demonstration counts and their evaluation (`eval_seconds`, which does not grow
    with the data) not, so a 600-demo cell goes by the 400-demo runs rather than by every run. Recorded runs
    include collecting data and building trunks that later cells reuse, so the estimate errs high; runs that
    reused another suite's evaluation (under a second) are left out, and so are runs that went on from an
    earlier invocation's training (`resumed_from_epoch` > 0: resumed or reused, their time is only the rest).
    """
    config = resolve(config)
    cells = select_cells(config)
    out = results_folder(config)
    _check_folder(out, config, write=False)
    runs = _earlier(out).get("runs", [])
    cells = _to_run(config, cells, runs)
    timed = [r for r in runs if r.get("cell_seconds", 0.0) >= 1.0 and not r.get("resumed_from_epoch")]

    def scaled(run: dict, ratio: float) -> float:
        evaluation = min(run.get("eval_seconds", 0.0), run["cell_seconds"])  # runs before it was recorded: none
        return (run["cell_seconds"] - evaluation) * ratio + evaluation

    def estimate(cell: Cell) -> float | None:
        for same in (("method", "task"), ("method",)):
            alike = [r for r in timed if all(r[k] == getattr(cell, k) for k in same)]
            if alike:
                nearest = min(alike, key=lambda r: abs(math.log(cell.demos / r["demos"])))["demos"]
                return float(np.median([scaled(r, cell.demos / nearest) for r in alike if r["demos"] == nearest]))
        return None

    lines = [f"{config.suite}: {len(cells)} cells to run into {out} (it records {len(runs)})"]
    if cells:
        lines.append(f"  {'task':14} {'demos':>5}  {'method':14} {'trunk':9} {'seed':>4}  estimate")
    unknown, total = 0, 0.0
    for cell in cells:
        seconds = estimate(cell)
        unknown += seconds is None
        total += seconds or 0.0
        shown = "?" if seconds is None else f"{seconds / 60:.0f} min"
        lines.append(
            f"  {cell.task:14} {cell.demos:>5}  {cell.method:14} {cell.representation:9} {cell.seed:>4}  {shown}"
        )
    if cells:
        lines.append(
            f"about {total / 3600:.1f} h of the recorded runs' machine"
            + (f"; {unknown} cells have no recorded run of their method to go by" if unknown else "")
        )
    return "\n".join(lines)


def results_folder(config: BenchConfig) -> Path:
    """Where the suite's results go: --out, else results/<suite>."""
    return config.out or Path("results") / config.suite


def _to_run(config: BenchConfig, cells: list[Cell], recorded_runs: list[dict]) -> list[Cell]:
    """The chosen cells the folder does not record yet (all of them with --redo)."""
    recorded = {run_key(r) for r in recorded_runs}
    return [c for c in cells if config.redo or run_key(asdict(c)) not in recorded]


def run_key(run: dict) -> tuple:
    """What identifies a run within a suite's folder: a later run with the same key replaces it."""
    return run["method"], run["task"], run["demos"], run["representation"], run["seed"]


def _earlier(out: Path) -> dict:
    """The folder's record from an earlier (perhaps filtered) invocation: its runs are kept unless redone."""
    saved = out / "results.json"
    return json.loads(saved.read_text()) if saved.is_file() else {}


def _peak_rss_mb() -> float:
    """The high-water mark of resident memory of this process and its finished children, MiB."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, children) / 1024.0
