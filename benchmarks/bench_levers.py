"""The levers of push success, each measured with `lmls` commands on the validation starts.

    python benchmarks/bench_levers.py --cells rand-frozen grid4-frozen --episodes 50
    python benchmarks/bench_levers.py --list

A cell is a dataset (an `lmls collect` command), a training run (`lmls train`)
and an evaluation (`lmls eval`), each written under --work and skipped when it
is already complete, so cells share datasets and runs and a rerun only does
what is missing. Levers are chosen on the val starts (--split val, the default:
base seed 1000, episode k drawn from SeedSequence([1000, k]), so the first 20
starts of a 50-episode cell are the starts of a 20-episode one); --split test
exists to report a chosen configuration once, never to choose one. Results (one record per cell, with the commands)
go to --out as JSON and a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lmls.machine import describe

# Datasets: name -> `lmls collect` arguments (besides --out).
DATASETS: dict[str, list[str]] = {
    "push100": shlex.split("--task push --episodes 100 --image-size 128 --action-noise 0.3 --seed 0"),
    "push100-clean": shlex.split("--task push --episodes 100 --image-size 128 --action-noise 0.0 --seed 0"),
    "push100-noise0.6": shlex.split("--task push --episodes 100 --image-size 128 --action-noise 0.6 --seed 0"),
    "push100-wide": shlex.split(
        "--task push --episodes 100 --image-size 128 --action-noise 0.3 --seed 0 --fov 120 --mount-offset 0 -0.1 0.1"
    ),
    "push100-wide-clean": shlex.split(
        "--task push --episodes 100 --image-size 128 --action-noise 0.0 --seed 0 --fov 120 --mount-offset 0 -0.1 0.1"
    ),
    "push200-clean": shlex.split("--task push --episodes 200 --image-size 128 --action-noise 0.0 --seed 0"),
    # the same push-v3 starts, other scripted experts (src/lmls/envs/carry_expert.py)
    "push-carry100": shlex.split("--task push-carry --episodes 100 --image-size 128 --seed 0"),
    "push-correct100": shlex.split("--task push-correct --episodes 100 --image-size 128 --seed 0"),
    "push-correct100-tilt30": shlex.split("--task push-correct --episodes 100 --image-size 128 --seed 0 --tilt 30"),
    "push-correct100-tilt15": shlex.split("--task push-correct --episodes 100 --image-size 128 --seed 0 --tilt 15"),
    "push-correct200": shlex.split("--task push-correct --episodes 200 --image-size 128 --seed 0"),
}

FROZEN = shlex.split("--stride 2 --input-size 128 --negatives 256 --temperature 0.1 --goal later")
FROZEN_STRIDE1 = shlex.split("--stride 1 --input-size 128 --negatives 256 --temperature 0.1 --goal later")
FROZEN_GOAL_LAST = shlex.split("--stride 2 --input-size 128 --negatives 256 --temperature 0.1 --goal last")
TCN_TRUNK = "runs/exp/pretrain-tcn/trunk.safetensors"


@dataclass
class Cell:
    """One row of the lever table."""

    lever: str
    """What this cell varies."""
    dataset: str
    """Key of DATASETS."""
    train: list[str]
    """`lmls train` arguments (besides the dataset and --out)."""
    planner: list[str] = field(default_factory=list)
    """Extra `lmls eval` arguments (planner settings)."""
    checkpoint: str = "best"
    """Which checkpoint of the run to evaluate: best (lowest validation InfoNCE) or last."""
    revision: str = ""
    """A code change the run needs that its arguments do not show (it enters the run's folder name)."""
    task: str = "push"
    """The task evaluated: its starts and success test, and the expert that renders each goal image."""


CELLS: dict[str, Cell] = {
    "rand-frozen": Cell("representation: random-init ResNet-18, frozen", "push100", [*FROZEN, "--epochs", "30"]),
    "grid4-frozen": Cell(
        "representation: random-init, frozen, 4x4 pooled features",
        "push100",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
    ),
    "tcn-frozen": Cell(
        "representation: TCN-pretrained trunk (lmls pretrain), frozen",
        "push100",
        [*FROZEN, "--epochs", "30", "--weights", "lmls", "--weights-path", TCN_TRUNK],
    ),
    "tcn-grid4-frozen": Cell(
        "representation: TCN-pretrained trunk, frozen, 4x4 pooled features",
        "push100",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4", "--weights", "lmls", "--weights-path", TCN_TRUNK],
    ),
    "finetune64": Cell(
        "representation: end to end from random init at 64 px",
        "push100",
        shlex.split("--mode finetune --input-size 64 --stride 2 --negatives 256 --temperature 0.1 --goal later")
        + shlex.split("--epochs 6"),
    ),
    "grid4-command": Cell(
        "execution: one Meta-World command per action (the hand's lag cuts it short)",
        "push100",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
        ["--executor", "command"],
    ),
    "grid4-oracle-gripper": Cell(
        "diagnostic: the expert opens and closes the gripper, LMLS only moves",
        "push100",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
        ["--oracle-gripper"],
    ),
    "grid4-oracle-gripper-command": Cell(
        "diagnostic: expert gripper, one command per action",
        "push100",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
        ["--oracle-gripper", "--executor", "command"],
    ),
    "grid4-horizon3": Cell(
        "planning horizon 3 (1024 random sequences through F)",
        "push100",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
        ["--horizon", "3", "--sequences", "1024"],
    ),
    "tcn-horizon3": Cell(
        "TCN-pretrained trunk with planning horizon 3",
        "push100",
        [*FROZEN, "--epochs", "30", "--weights", "lmls", "--weights-path", TCN_TRUNK],
        ["--horizon", "3", "--sequences", "1024"],
    ),
    "grid4-direction": Cell(
        "action encoding: unit direction + median step (authors' code)",
        "push100",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4", "--encoding", "direction"],
    ),
    "grid4-clean": Cell(
        "demo noise 0 (clean expert)", "push100-clean", [*FROZEN, "--epochs", "30", "--pool-grid", "4"]
    ),
    "tcn-clean": Cell(
        "TCN-pretrained trunk on clean demonstrations",
        "push100-clean",
        [*FROZEN, "--epochs", "30", "--weights", "lmls", "--weights-path", TCN_TRUNK],
    ),
    "grid4-noise0.6": Cell("demo noise 0.6", "push100-noise0.6", [*FROZEN, "--epochs", "30", "--pool-grid", "4"]),
    "grid4-wide": Cell(
        "camera: 120 deg field of view, raised 0.1 m and pulled back 0.1 m",
        "push100-wide",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
    ),
    "grid4-wide-clean": Cell(
        "camera (wide, as grid4-wide) on clean demonstrations",
        "push100-wide-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
    ),
    "grid4-wide-clean-s1": Cell(
        "camera (wide) on clean demonstrations (training seed 1)",
        "push100-wide-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4", "--seed", "1"],
    ),
    "grid4-wide-clean-s2": Cell(
        "camera (wide) on clean demonstrations (training seed 2)",
        "push100-wide-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4", "--seed", "2"],
    ),
    "grid4-clean200": Cell(
        "data: 200 clean demonstrations instead of 100",
        "push200-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
    ),
    "grid4-clean-stride1": Cell(
        "action magnitude: stride 1 (consecutive frames, half the step) on clean demonstrations",
        "push100-clean",
        [*FROZEN_STRIDE1, "--epochs", "30", "--pool-grid", "4"],
    ),
    "grid4-clean-goal-last": Cell(
        "training goal: the episode's last frame (the paper) on clean demonstrations",
        "push100-clean",
        [*FROZEN_GOAL_LAST, "--epochs", "30", "--pool-grid", "4"],
    ),
    "grid4-clean-horizon3": Cell(
        "planning horizon 3 on clean demonstrations",
        "push100-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
        ["--horizon", "3", "--sequences", "1024"],
    ),
    "grid4-clean-floor": Cell(
        "standardisation: trunk-feature std floored at 1% of the mean (was 1e-6: dead features blew up)",
        "push100-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
        revision="stdfloor",
    ),
    "grid4-clean-floor-s1": Cell(
        "standardisation floor 1% (training seed 1)",
        "push100-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4", "--seed", "1"],
        revision="stdfloor",
    ),
    "grid4-clean-nofloor-s1": Cell(
        "standardisation floor 1e-6 only (as before; training seed 1)",
        "push100-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4", "--seed", "1", "--std-floor", "0"],
    ),
    "grid4-clean-floor-s2": Cell(
        "standardisation floor 1% (training seed 2)",
        "push100-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4", "--seed", "2"],
        revision="stdfloor",
    ),
    "grid4-clean-nofloor-s2": Cell(
        "standardisation floor 1e-6 only (as before; training seed 2)",
        "push100-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4", "--seed", "2", "--std-floor", "0"],
    ),
    "grid4-clean-grasp10": Cell(
        "execution: a blocking grasp (hand held still for 10 steps while the gripper changes) on clean demos",
        "push100-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
        ["--gripper-steps", "10"],
    ),
    "grid4-clean-oracle-gripper": Cell(
        "diagnostic: expert gripper on clean demonstrations",
        "push100-clean",
        [*FROZEN, "--epochs", "30", "--pool-grid", "4"],
        ["--oracle-gripper"],
    ),
}

# Push-v3's starts demonstrated by other scripted experts, or seen by another camera; each cell is evaluated
# on its dataset's task, whose expert renders the goal images. name -> (lever, dataset, task)
PUSH_VARIANTS: dict[str, tuple[str, str, str]] = {
    "grid4-carry": ("expert: descends open, holds still while it grips, carries", "push-carry100", "push-carry"),
    "grid4-correct": (
        "expert: arrives up to 1.5 cm off, slides onto the puck, grips, carries",
        "push-correct100",
        "push-correct",
    ),
    "grid4-correct200": ("data: 200 demonstrations instead of 100", "push-correct200", "push-correct"),
    "grid4-correct-tilt15": ("camera pitched 15 deg forward", "push-correct100-tilt15", "push-correct"),
    "grid4-correct-tilt30": (
        "camera pitched 30 deg forward, so the goal stays in view",
        "push-correct100-tilt30",
        "push-correct",
    ),
}
for _seed in (0, 1, 2):
    for _name, (_lever, _dataset, _task) in PUSH_VARIANTS.items():
        CELLS[_name + (f"-s{_seed}" if _seed else "")] = Cell(
            f"{_lever} ({_task}; training seed {_seed})",
            _dataset,
            [*FROZEN, "--epochs", "30", "--pool-grid", "4", *(["--seed", str(_seed)] if _seed else [])],
            task=_task,
        )


# `lmls demo`'s recipe (the cpu preset on its push-correct data) and the levers that would make it cheaper, each
# with three training seeds on the same demonstrations; `--compare demo demo-views1 ...` gives the paired verdict.
DEMO_VARIANTS: dict[str, tuple[str, list[str]]] = {
    "demo": ("the demo's recipe: 4 augmented views cached per frame, 40 epochs", ["--epochs", "40"]),
    "demo-views1": ("1 augmented view cached per frame (5 trunk passes -> 2)", ["--epochs", "40", "--views", "1"]),
    "demo-views1-e20": ("1 augmented view, 20 epochs", ["--epochs", "20", "--views", "1"]),
    "demo-e20": ("4 augmented views, 20 epochs", ["--epochs", "20"]),
}
for _seed in (0, 1, 2):
    for _name, (_lever, _args) in DEMO_VARIANTS.items():
        CELLS[_name + (f"-s{_seed}" if _seed else "")] = Cell(
            f"{_lever} (push-correct; training seed {_seed})",
            "push-correct100-tilt15",
            [*FROZEN, "--pool-grid", "4", *_args, *(["--seed", str(_seed)] if _seed else [])],
            task="push-correct",
        )


def lmls(args: list[str], log: Path) -> None:
    """Runs one lmls command, its output appended to `log`; raises on failure."""
    command = [sys.executable, "-m", "lmls", *args]
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as handle:
        handle.write(f"$ lmls {shlex.join(args)}\n")
        handle.flush()
        done = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, check=False)
    if done.returncode != 0:
        raise SystemExit(f"lmls {shlex.join(args)} failed with exit {done.returncode}; see {log}")


def run_key(cell: Cell) -> str:
    """Runs are shared by cells that differ only in planner settings, or in epochs where the last checkpoint is
    evaluated (a run resumes to more); the best checkpoint of a longer run is not the shorter run's best."""
    import hashlib

    args = list(cell.train)
    if "--epochs" in args and cell.checkpoint == "last":
        del args[args.index("--epochs") : args.index("--epochs") + 2]
    key = f"{cell.dataset}-" + hashlib.sha1(json.dumps(args).encode()).hexdigest()[:8]
    return f"{key}-{cell.revision}" if cell.revision else key


def run_cell(
    name: str, cell: Cell, work: Path, episodes: int, max_steps: int, workers: int, split: str, goal: str
) -> dict[str, object]:
    log = work / "logs" / f"{name}.log"
    dataset = work / "data" / cell.dataset
    commands = []
    collect = [*DATASETS[cell.dataset], "--out", str(dataset), "--no-progress"]
    commands.append("lmls collect " + shlex.join(collect))
    if not (dataset / "meta" / "info.json").is_file():
        lmls(["collect", *collect], log)
    run = work / "runs" / run_key(cell)
    # The cells name what they change from the paper's hyper-parameters with a frozen trunk.
    base = ["--preset", "paper"] + ([] if "--mode" in cell.train else ["--mode", "frozen"])
    train = [str(dataset), "--out", str(run), *base, *cell.train, "--no-progress"]
    commands.append("lmls train " + shlex.join(train))
    epochs = int(cell.train[cell.train.index("--epochs") + 1])
    from lmls.models.checkpoint import last_checkpoint

    last = last_checkpoint(run) / "config.json"
    if not (last.is_file() and json.loads(last.read_text())["epoch"] >= epochs):
        lmls(["train", *train], log)
    checkpoint = run / "checkpoints" / cell.checkpoint
    out = work / "evals" / f"{name}-{episodes}-{split}-{goal}"
    evaluate = [str(checkpoint), "--task", cell.task, "--episodes", str(episodes), "--max-steps", str(max_steps)]
    evaluate += ["--split", split, "--goal", goal]
    evaluate += [*cell.planner, "--workers", str(workers), "--out", str(out), "--no-progress"]
    commands.append("lmls eval " + shlex.join(evaluate))
    if not (out / "eval_info.json").is_file():
        lmls(["eval", *evaluate], log)
    info = json.loads((out / "eval_info.json").read_text())
    saved = json.loads((checkpoint / "config.json").read_text())
    train_seconds = sum(json.loads(line).get("train/epoch_seconds", 0.0) for line in (run / "metrics.jsonl").open())
    return {
        "cell": name,
        "lever": cell.lever,
        "commands": commands,
        "episodes": info["episodes"],
        "successes": info["successes"],
        "success_rate": info["success_rate"],
        "ci95": info["ci95"],
        "successes_any": info["successes_any"],
        "task": cell.task,
        "split": info["split"],
        "goal": info["goal"],
        "eval_base_seed": info["seeds"]["base_seed"],
        "max_steps": max_steps,
        "executor": info.get("executor", "command"),  # evaluations older than the servo used one command
        "mean_sim_steps": info.get("mean_sim_steps"),
        "checkpoint": cell.checkpoint,
        "checkpoint_epoch": saved["epoch"],
        "val_top1": saved["metrics"].get("val/top1"),
        "val_gripper_accuracy": saved["metrics"].get("val/gripper_accuracy"),
        "outcomes_end": [int(r["success_end"]) for r in info["records"]],  # by start, for paired comparisons
        "eval_seconds": info["seconds"],
        "train_epoch_seconds": train_seconds,
    }


def markdown(rows: list[dict[str, object]]) -> str:
    lines = [
        "| cell | lever | starts, goals | success_end | rate | 95% CI | success_any | val top-1 | epoch |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        low, high = r["ci95"]
        top1 = "—" if r["val_top1"] is None else f"{r['val_top1']:.2f}"
        protocol = f"{r.get('split', 'val')}, {r.get('goal', 'replica')}"  # records made before both were options
        anywhere = r.get("successes_any", r["successes"] if "split" not in r else "—")
        lines.append(
            f"| {r['cell']} | {r['lever']} | {protocol} | {r['successes']}/{r['episodes']} | {r['success_rate']:.0%} | "
            f"{low:.0%}–{high:.0%} | {anywhere} | {top1} | {r['checkpoint_epoch']} |"
        )
    return "\n".join(lines) + "\n"


def seed_group(rows: list[dict[str, object]], base: str) -> list[dict[str, object]]:
    """A cell's rows over training seeds: `base` (seed 0) and `base-s1`, `base-s2`, ..."""
    pattern = re.compile(re.escape(base) + r"(-s\d+)?")
    return sorted((r for r in rows if pattern.fullmatch(str(r["cell"]))), key=lambda r: str(r["cell"]))


def compare(rows: list[dict[str, object]], bases: list[str]) -> list[dict[str, object]]:
    """Each group's mean success_end over seeds with its seed-aware interval, and its paired difference from the
    first group's (same starts and goals; `lmls.evaluation.statistics`)."""
    from lmls.evaluation.statistics import paired_difference, seed_interval, verdict

    groups = {base: seed_group(rows, base) for base in bases}
    missing = [base for base, group in groups.items() if not group or any("outcomes_end" not in r for r in group)]
    if missing:
        raise SystemExit(f"no finished cells with per-start outcomes for {missing}; run them first")
    reference = np.array([r["outcomes_end"] for r in groups[bases[0]]])
    out = []
    for base, group in groups.items():
        outcomes = np.array([r["outcomes_end"] for r in group])
        rate = seed_interval(outcomes.sum(axis=1), [outcomes.shape[1]] * len(group))
        entry = {
            "group": base,
            "cells": [r["cell"] for r in group],
            "successes": [int(k) for k in outcomes.sum(axis=1)],
            "episodes": int(outcomes.shape[1]),
            "rate": rate.estimate,
            "ci95": rate.as_list(),
        }
        if base != bases[0]:
            diff = paired_difference(outcomes, reference)
            entry |= {
                "versus": bases[0],
                "difference": diff.estimate,
                "difference_ci95": diff.as_list(),
                "verdict": verdict(diff, min(len(outcomes), len(reference))),
            }
        out.append(entry)
        line = f"{base}: success_end {entry['successes']} of {entry['episodes']}, {100 * rate.estimate:.0f}% "
        line += f"({100 * rate.low:.0f}-{100 * rate.high:.0f})"
        if base != bases[0]:
            line += f"; minus {bases[0]}: {100 * diff.estimate:+.0f} points "
            line += f"({100 * diff.low:+.0f} to {100 * diff.high:+.0f}): {entry['verdict']}"
        print(line, flush=True)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cells", nargs="*", default=[], help="cells to run (see --list)")
    parser.add_argument("--list", action="store_true", help="list the cells and exit")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per cell")
    parser.add_argument("--max-steps", type=int, default=150, help="controller steps per episode")
    parser.add_argument("--workers", type=int, default=2, help="evaluation processes")
    parser.add_argument(
        "--split",
        choices=("val", "test"),
        default="val",
        help="evaluation starts: val to choose levers on, test to report",
    )
    parser.add_argument(
        "--goal",
        choices=("independent", "replica", "perturbed"),
        default="independent",
        help="goal images (lmls eval --goal)",
    )
    parser.add_argument("--work", type=Path, default=Path("runs/levers"), help="datasets, runs and evals")
    parser.add_argument("--out", type=Path, default=Path("results/levers.json"))
    parser.add_argument(
        "--compare",
        nargs="*",
        default=[],
        help="cell names without their -sN seed suffix: after the run, each group's success_end over its seeds, "
        "and its paired difference from the first group's (95%% intervals over seeds and starts)",
    )
    args = parser.parse_args()

    def this_protocol(rows: list[dict[str, object]]) -> list[dict[str, object]]:  # the rows --compare reads
        wanted = (args.episodes, args.split, args.goal)
        return [r for r in rows if (r["episodes"], r.get("split"), r.get("goal")) == wanted]

    if args.compare and not args.cells:  # the comparisons of cells already run, written into --out
        record = json.loads(args.out.read_text()) if args.out.is_file() else {"cells": []}
        record["comparisons"] = compare(this_protocol(record["cells"]), args.compare)
        args.out.write_text(json.dumps(record, indent=2) + "\n")
        return
    if args.list or not args.cells:
        for name, cell in CELLS.items():
            print(f"{name:18s} {cell.lever}")
        return
    unknown = [c for c in args.cells if c not in CELLS]
    if unknown:
        raise SystemExit(f"unknown cells {unknown}; valid: {', '.join(CELLS)}")
    os.environ.setdefault("MUJOCO_GL", "egl")
    previous = json.loads(args.out.read_text())["cells"] if args.out.is_file() else []
    rows = {(r["cell"], r["episodes"], r.get("split", "val"), r.get("goal", "replica")): r for r in previous}
    for name in args.cells:
        started = time.perf_counter()
        row = run_cell(name, CELLS[name], args.work, args.episodes, args.max_steps, args.workers, args.split, args.goal)
        row["wall_seconds"] = time.perf_counter() - started
        rows[(name, row["episodes"], args.split, args.goal)] = row
        print(markdown([row]).splitlines()[-1], flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        record = {"machine": describe(), "cells": list(rows.values())}
        args.out.write_text(json.dumps(record, indent=2) + "\n")
        args.out.with_suffix(".md").write_text(markdown(list(rows.values())))
    if args.compare:
        comparisons = compare(this_protocol(list(rows.values())), args.compare)
        record = {"machine": describe(), "cells": list(rows.values()), "comparisons": comparisons}
        args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
