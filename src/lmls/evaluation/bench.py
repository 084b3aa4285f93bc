"""`lmls bench SUITE`: the paper's comparisons, regenerated end to end with honest statistics.

A suite (`lmls.evaluation.suites`) is a list of cells: method x task x demos x
representation x seed. Each cell collects its demonstrations, trains its
method and evaluates it on the same starts (--split: test, base seed 2000, by
default) and goal images (--goal: independent demonstrations by default) as
every other method of the same task, so differences are the methods' and are
compared paired. Every stage (`lmls.evaluation.stages`) is cached under `--work`
(shared by all suites) and skipped when finished, so an interrupted bench
resumes; `results/<suite>/` gets results.json (every run and the pooled
aggregates, wall time and memory), tables.md in the layout of the paper's
tables, and PNG plots. A results folder made with other settings is refused
rather than mixed (`lmls.evaluation.bench_folder`).

Every run is the `cpu` training preset with the bench's options on top. The
paper's push runs on --push-task (default push-correct: an expert of ours that
slides onto the puck, which Meta-World's push expert does not teach), and
every cell's wrist camera is pitched --tilt degrees forward (default 15).

Representation: `pretrain` gives each task a trunk made by `lmls pretrain` on
demonstrations of the *other* paper tasks only (cached per task), so no cell
sees its own task before training; `random` is the random-init trunk; `file`
uses --weights/--weights-path (e.g. the user's R3M) for every cell.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import resource
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from lmls.atomic import write_text
from lmls.config_io import config_to_dict
from lmls.envs.human_like import Demonstrators, check_demonstrations
from lmls.envs.starts import Split
from lmls.errors import ConfigError
from lmls.evaluation import cell_stages
from lmls.evaluation.bench_compare import compare_runs
from lmls.evaluation.bench_folder import check_folder, evaluation_protocol
from lmls.evaluation.bench_launcher import SubmititConfig
from lmls.evaluation.config import check_protocol
from lmls.evaluation.goal_images import GoalImage
from lmls.evaluation.statistics import seed_interval
from lmls.evaluation.suites import SUITES, Budget, Cell
from lmls.file_lock import locked
from lmls.machine import describe
from lmls.models.config import TrunkWeights

log = logging.getLogger(__name__)

STOP_RULES = ("none", "val")
"""--stop-rule's values."""

__all__ = [
    "STOP_RULES",
    "Bench",
    "BenchConfig",
    "migrate",
    "plan_bench",
    "resolve",
    "run_bench",
    "run_key",
    "select_cells",
]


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
    """Training seeds per cell (None: the suite's, 3; smoke 1)."""
    episodes: int | None = None
    """Evaluation episodes per run (None: the suite's, 50; smoke 2)."""
    max_steps: int | None = None
    """Controller steps per evaluation episode (None: the suite's, 150; smoke 4)."""
    image_size: int | None = None
    """Wrist-camera resolution of the demonstrations, pixels (None: the suite's, 128; smoke 32)."""
    push_task: str = "push-correct"
    """The lmls task behind the paper's push: push-correct (an expert of ours that arrives beside the puck and
    slides onto it) or push (Meta-World's scripted expert); docs/LEARNING.md compares them."""
    tilt: float = 15.0
    """Wrist camera pitched forward, degrees, in every cell's demonstrations and evaluation (0: Meta-World's
    almost straight-down view)."""
    approach_offset: float = 0.0
    """Corrective demonstrations in every cell's own data, cm (lmls collect --approach-offset; the trunks'
    pre-training data keeps the experts' own): the expert aims up to this far beside the object, then recovers
    onto it. 0: the experts' own demonstrations."""
    demonstrators: Demonstrators = "expert"
    """Who demonstrates in every cell's own data, as lmls collect --demonstrators: expert, the scripted experts
    as they are, or mixed, human-like demonstrators of several styles (pace, pauses, hesitations, tremor,
    approach side). The trunks' pre-training data stays the experts'."""
    stride: int = 2
    """Frame sub-sampling for every method."""
    pool_grid: int = 4
    """Trunk feature grid for every method: 1 is the paper's global average pool, k a k x k grid (512 k^2
    features)."""
    representation: str = "pretrain"
    """pretrain (lmls pretrain on the other paper tasks, per task), random, or file (--weights-path)."""
    weights: TrunkWeights = TrunkWeights.R3M
    """representation file: the kind of --weights-path (r3m, torchvision or lmls)."""
    weights_path: Path | None = None
    """representation file: the local weights every cell uses."""
    pretrain_demos: int | None = None
    """Demonstrations of each other task for the pre-trained trunk (None: the suite's, 100; smoke 1)."""
    pretrain_steps: int | None = None
    """lmls pretrain steps per trunk (None: the suite's, 300; smoke 2)."""
    lmls_epochs: int | None = None
    """LMLS epochs with cached frozen features (None: the suite's, 30; the paper's 500 is a GPU schedule)."""
    bc_epochs: int | None = None
    """BC epochs (None: the suite's, 200, the paper's)."""
    ibc_epochs: int | None = None
    """IBC epochs (None: the suite's, 100; paper: 500)."""
    ibc_negatives: int = 1024
    """IBC counter-examples per batch (paper: 4096 per sample)."""
    iql_steps: int | None = None
    """IQL gradient steps (None: the suite's, 20000; paper: 500k)."""
    negatives: int = 256
    """LMLS InfoNCE negatives."""
    temperature: float = 0.1
    """InfoNCE temperature of LMLS and IBC (paper: 1, raw cosines)."""
    split: Split = Split.TEST
    """Evaluation starts of every cell: test (base seed 2000, to report) or val (base seed 1000, the starts
    levers and defaults are chosen on)."""
    goal: GoalImage = GoalImage.INDEPENDENT
    """Goal images of every cell: independent (a second, noisy demonstration's end view), replica (the expert's
    own, pixel-exact) or perturbed (the replica's scene from a displaced camera, --goal-offset)."""
    goal_offset: tuple[float, float] = (1.0, 2.0)
    """perturbed goals: the camera's displacement, centimetres and degrees."""
    stop_rule: Literal["none", "val"] = "none"
    """When methods planned with d (LMLS and its ablations) stop: none (they run to the step limit, as the
    authors' code does) or val (each run is first evaluated on the val starts without a stop, `lmls stop-rule`
    picks its stop test there, and the reported evaluation stops by it; with --split val, each val start is
    reported under the test picked on the other half of them)."""
    gripper_patience: int = 1
    """Controller steps in a row G must decide the other gripper state before every method's controller changes
    to it (`lmls eval --gripper-patience`; 1: at once, the paper's). Runs whose demonstrations held the gripper
    in one state hold it regardless."""
    checkpoint: Literal["best", "last"] = "best"
    """The checkpoint of every method's run that is evaluated: best, the epoch with the lowest validation loss
    (LMLS's InfoNCE distance loss, each baseline's own loss), or last, the final epoch. The paper does not say
    which it evaluates."""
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
    """Processes simulating episodes in parallel, in collections and evaluations (None: the suite's, 2; smoke
    1); the data and results equal a serial run's."""
    progress: bool = True
    """Show progress bars."""
    plan: bool = False
    """List the chosen cells the results folder does not record yet, each with a time estimated from the folder's
    recorded runs of its method, and exit without running anything."""
    migrate: bool = False
    """Convert the results folder's bench_config.json of an earlier protocol version to this one, and exit."""
    launcher: Literal["local", "submitit"] = "local"
    """local: the cells run one after another in this process; submitit: each cell is a job through submitit
    (SLURM on a cluster, local processes elsewhere), all adding to one results folder under its lock."""
    submitit: SubmititConfig = field(default_factory=SubmititConfig)
    """--launcher submitit: where and how the jobs run."""

    def __post_init__(self) -> None:
        SUITES.get(self.suite)
        self.split, self.goal, self.goal_offset = check_protocol(self.split, self.goal, self.goal_offset)
        check_demonstrations(self.approach_offset, self.demonstrators)
        if self.stop_rule not in STOP_RULES:
            raise ConfigError(f"stop_rule must be one of {', '.join(STOP_RULES)}, got {self.stop_rule!r}")
        if self.checkpoint not in ("best", "last"):
            raise ConfigError(f"checkpoint must be best or last, got {self.checkpoint!r}")
        if self.gripper_patience < 1:
            raise ConfigError(f"gripper_patience must be >= 1 steps, got {self.gripper_patience}")
        if self.representation not in ("pretrain", "random", "file"):
            raise ConfigError(f"representation must be pretrain, random or file, got {self.representation!r}")
        if self.representation == "file" and self.weights_path is None:
            raise ConfigError("representation file needs --weights-path (and --weights r3m|torchvision|lmls)")
        self.weights = TrunkWeights(self.weights)
        from lmls.envs.metaworld_tasks import TASKS

        if TASKS.get(self.push_task).env_name != "push-v3":
            pushes = [n for n in TASKS.names() if TASKS.get(n).env_name == "push-v3"]
            raise ConfigError(f"push_task must be a push-v3 task ({', '.join(pushes)}), got {self.push_task!r}")


@dataclass(frozen=True)
class Bench:
    """A bench invocation resolved once: its options, and the suite's budget with the options given over it."""

    config: BenchConfig
    """The options as given (a budget option left unset is None here)."""
    budget: Budget
    """The suite's budget, with every budget option that was given in its place."""

    def setting(self, name: str) -> Any:
        """A budget field, or else an option, by name (what a method's `budget` names)."""
        return getattr(self.budget, name) if name in Budget.__dataclass_fields__ else getattr(self.config, name)

    def as_dict(self) -> dict[str, Any]:
        """The options as results.json records them: every unset budget option at the value it took."""
        return config_to_dict(self.config) | asdict(self.budget)


def resolve(config: BenchConfig) -> Bench:
    """The invocation with the suite's budget, and each budget option that was given in its place."""
    defaults = SUITES.get(config.suite).budget
    given = {k: getattr(config, k) for k in Budget.__dataclass_fields__ if getattr(config, k) is not None}
    return Bench(config, dataclasses.replace(defaults, **given))


def _cells(bench: Bench, seeds: int | None = None) -> list[Cell]:
    return SUITES.get(bench.config.suite).cells(bench.config.representation, seeds or bench.budget.seeds)


# --- the whole suite --------------------------------------------------------------------------------------------

_FILTERS = {
    "tasks": "task",
    "methods": "method",
    "demos": "demos",
    "representations": "representation",
    "train_seeds": "seed",
}
"""Option -> the Cell field it filters: these choose which cells run, not what a cell measures."""
_HOW = ("out", "work", "seeds", "redo", "workers", "progress", "plan", "migrate", "launcher", "submitit")
"""Options that say how the suite runs, not what it measures (runs are keyed by seed)."""


def _identity(bench: Bench) -> dict[str, Any]:
    """What the folder's runs were made with (bench_config.json): the options that change a cell's result, the
    suite's expert revisions and lmls eval's protocol."""
    identity = {k: v for k, v in bench.as_dict().items() if k not in (*_HOW, *_FILTERS)}
    identity["task_revisions"] = task_revisions(bench)
    return identity | {f"evaluation.{k}": v for k, v in evaluation_protocol().items()}


def select_cells(bench: Bench) -> list[Cell]:
    """The suite's cells that pass --tasks, --methods and --demos; a filter naming nothing in the suite is refused."""
    config = bench.config
    cells = _cells(bench)
    for name, field_name in _FILTERS.items():
        wanted = getattr(config, name)
        offered = list(dict.fromkeys(getattr(c, field_name) for c in cells))
        unknown = [w for w in wanted if w not in offered]
        if unknown:
            within = f" with --seeds {bench.budget.seeds}" if field_name == "seed" else ""
            raise ConfigError(
                f"--{name.replace('_', '-')} {' '.join(map(str, unknown))}: not in suite {config.suite}{within}; "
                f"its {name.replace('_', ' ')} are {', '.join(map(str, offered))}"
            )
        if wanted:
            cells = [c for c in cells if getattr(c, field_name) in wanted]
    return cells


def task_revisions(bench: Bench) -> dict[str, int]:
    """The expert revision of each of the suite's simulated tasks that has one (a folder holds one revision)."""
    from lmls.envs.metaworld_tasks import TASKS

    tasks = dict.fromkeys(cell_stages.sim_task(bench.config, cell.task) for cell in _cells(bench))
    return {task: TASKS.get(task).revision for task in tasks if TASKS.get(task).revision}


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
    """One row per group (runs that differ only in seed): per-seed counts, the headline success rate (mean over
    seeds of success_end; success_any for runs made before it was recorded) with its seed-aware interval, and
    success_any beside it."""
    groups: dict[tuple, list[dict]] = {}
    for run in runs:
        groups.setdefault((run["method"], run["task"], run["demos"], run["representation"]), []).append(run)
    rows = []
    for (method, task, demos, representation), members in groups.items():
        members = sorted(members, key=lambda r: r["seed"])
        rule = "success_end" if all("success_end" in r for r in members) else "success_any"
        episodes = [r["episodes"] for r in members]
        headline = [r[rule] for r in members]
        anywhere = [r["success_any"] for r in members]
        interval = seed_interval(headline, episodes)
        any_interval = seed_interval(anywhere, episodes)
        sides = [r["sides"] for r in members if "sides" in r]
        common = [k for k in sides[0] if all(k in s for s in sides)] if sides else []  # older runs lack goal_side
        extra = {"sides": {k: sum(s[k] for s in sides) for k in common}} if sides else {}
        rates = [k / n for k, n in zip(headline, episodes, strict=True)]
        rows.append(
            {
                **extra,
                "method": method,
                "task": task,
                "demos": demos,
                "representation": representation,
                "seeds": [r["seed"] for r in members],
                "rule": rule,
                "per_seed": headline,
                "per_seed_any": anywhere,
                "episodes": sum(episodes),
                "successes": sum(headline),
                "rate": interval.estimate,
                "ci95": interval.as_list(),
                "success_any": sum(anywhere),
                "rate_any": any_interval.estimate,
                "ci95_any": any_interval.as_list(),
                "ci_method": "hierarchical bootstrap over seeds and episodes, 95%",
                "seed_rate_mean": float(np.mean(rates)),
                "seed_rate_std": float(np.std(rates)),
            }
        )
    return rows


def run_bench(config: BenchConfig) -> Path:
    """Runs (or resumes) every cell of the suite; writes results.json, tables.md and plots; returns the folder."""
    from lmls.data.inspect import digest
    from lmls.evaluation.bench_report import differing_inputs, write_report

    bench = resolve(config)
    cells = select_cells(bench)
    out = results_folder(config)
    check_folder(out, _identity(bench))
    os.environ.setdefault("MUJOCO_GL", "egl")
    started = time.perf_counter()
    earlier = _earlier(out)
    cells = _to_run(config, cells, earlier.get("runs", []))
    done: list[dict] = []  # the runs this invocation made
    suite_seeds = max(bench.budget.seeds, SUITES.get(config.suite).budget.seeds)
    suite_cells = len(_cells(bench, suite_seeds))
    for cell in cells:
        t0 = time.perf_counter()
        dataset = cell_stages.dataset(bench, cell.task, cell.demos)
        checkpoint, reached = cell_stages.train(bench, cell, dataset)
        _, trunk = cell_stages.trunk(bench, cell)  # built by _train; None for the random-init trunk
        info = cell_stages.evaluate(bench, cell, checkpoint)
        done.append(
            {
                **asdict(cell),
                "episodes": info["episodes"],
                "success_end": info["successes"],
                "success_any": info["successes_any"],
                "rate": info["success_rate"],
                "ci95": info["ci95"],
                "outcomes_end": [int(r["success_end"]) for r in info["records"]],  # by start: paired comparisons
                "outcomes_any": [int(r["success_any"]) for r in info["records"]],
                "eval_split": info["split"],
                "eval_goal": info["goal"],
                "eval_base_seed": info["seeds"]["base_seed"],
                "goal_camera_offset_cm": info["goal_camera_offset_cm"],
                "goal_camera_offset_deg": info["goal_camera_offset_deg"],
                "goal_fallbacks": info["goal_fallbacks"],
                "dataset_digest": digest(dataset),  # a re-collected dataset is the same if these are
                **({"trunk_digest": cell_stages.file_digest(trunk)} if trunk is not None and trunk.is_file() else {}),
                "checkpoint": str(checkpoint),
                **({"checkpoint_digest": info["checkpoint_digest"]} if "checkpoint_digest" in info else {}),
                "eval_dir": info["eval_dir"],
                "eval_seconds": info["seconds"],
                "cell_seconds": time.perf_counter() - t0,
                "resumed_from_epoch": reached,  # > 0: cell_seconds covers only what this invocation trained
                **({"sides": _sides(info["records"])} if cell.task == "obstacle-push" else {}),
                **({"stop_rule": info["stop_rule"]} if "stop_rule" in info else {}),
            }
        )
        # Two invocations may fill one folder at once: each adds its runs to the latest record.
        with locked(out / ".lock"):
            latest = _earlier(out)
            mine = {run_key(r) for r in done}  # they replace the folder's runs of the same cells (--redo)
            runs = [r for r in latest.get("runs", []) if run_key(r) not in mine] + done
            record = {
                "suite": config.suite,
                "config": bench.as_dict(),
                "machine": describe(),
                "wall_seconds": latest.get("wall_seconds", 0.0) + time.perf_counter() - started,
                "peak_rss_mb": max(latest.get("peak_rss_mb", 0.0), _peak_rss_mb()),
                "finished_cells": len(runs),
                "suite_cells": suite_cells,
                "runs": runs,
                "aggregates": _aggregate(runs),
                "comparisons": compare_runs(runs, runs),
            }
            write_text(out / "results.json", json.dumps(record, indent=2) + "\n")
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
    bench = resolve(config)
    cells = select_cells(bench)
    out = results_folder(config)
    check_folder(out, _identity(bench), write=False)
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


def migrate(config: BenchConfig) -> str:
    """`lmls bench SUITE --migrate`: converts the results folder to this protocol version once (its runs'
    aggregates and tables.md recomputed); says what it did."""
    from lmls.evaluation.bench_folder import migrate_folder
    from lmls.evaluation.bench_report import write_report

    out = results_folder(config)
    said = migrate_folder(out, lambda runs: {"aggregates": _aggregate(runs), "comparisons": compare_runs(runs, runs)})
    if (out / "results.json").is_file():
        write_report(out, _earlier(out))
    return said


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
