"""LMLS's training settings, checkpoint and planner horizon, on the val starts.

    python benchmarks/bench_dynamics_weight.py runs/bench/runs/pick-place-100-128px-tilt15-lmls-s{0,1,2}-* \
        --task pick-place --weights 1 128 --horizons 1 3 --out results/dynamics_weight.json
    python benchmarks/bench_dynamics_weight.py runs/bench/runs/pick-place-100-128px-tilt15-lmls-s{0,1,2}-* \
        --task pick-place --weights 1 --variants goal=last epochs=100 --out results/goal-pick-place.json

Each RUN is an LMLS training run (a bench run folder). For every lambda_F in --weights other than the run's own,
and for every --variants entry (training options as the CLI's flags name them, `name:key=value,key=value`;
the name defaults to the settings), the run is trained again from its own config.json with only those options
changed (same data, trunk, seed and epochs unless named) into --work. Every run in every variant is then
evaluated with `lmls eval` from each of its --checkpoints at every horizon in --horizons (horizon > 1 with each
--horizon-costs), on the val starts with independent goals, without a stop.
Per cell the JSON holds each run's success_end and success_any, the success_end of the stop test `lmls stop-rule`
chooses on that same evaluation (optimistic: chosen and counted on the same episodes), each run's held-out
diagnostics (`lmls eval --held-out`: F rolled out along held-out demonstrations), the commands and the machine.
Each row is paired (the same starts and goals) against the first weight, the first checkpoint and, at a horizon
> 1, horizon 1, all else equal; another checkpoint or horizon is the same trained run, another weight or variant
is not.
Folders already in --work are reused, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shlex
import time
from pathlib import Path

import numpy as np

from bench_levers import lmls  # a sibling script: python puts its folder on the path
from lmls.machine import describe


def variant(text: str) -> tuple[str, dict]:
    """(name, {option: value}) of a --variants entry `name:key=value,key=value` (values as JSON, else strings)."""
    name, _, settings = text.partition(":") if ":" in text.split("=")[0] else ("", "", text)
    options = {}
    for setting in settings.split(","):
        key, equals, value = setting.partition("=")
        if not equals or not key:
            raise SystemExit(f"--variants {text!r}: each setting is key=value (a training option's flag name)")
        try:
            options[key.replace("-", "_")] = json.loads(value)
        except json.JSONDecodeError:
            options[key.replace("-", "_")] = value
    return name or "-".join(f"{k}-{v}" for k, v in options.items()), options


def retrained(run: Path, name: str, options: dict, work: Path) -> Path:
    """`run` trained again with `options` changed, as `work/<run>-<name>` (the run itself where its config
    already has every one of them)."""
    from lmls.config_io import flat_config
    from lmls.evaluation.stages import train_stage
    from lmls.training.config import LMLSConfig

    saved = json.loads((run / "config.json").read_text())["config"]
    values: dict = {}

    def leaves(tree: dict) -> None:  # flat_config takes the leaf names the CLI's flags use
        for key, value in tree.items():
            if isinstance(value, dict):
                leaves(value)
            else:
                values[key] = value

    leaves(saved)
    if all(values.get(key) == value for key, value in options.items()):
        return run
    out = work / f"{run.name}-{name}"
    train_stage(flat_config(LMLSConfig, **(values | options | {"out": str(out)})))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="LMLS run folders (one per training seed)")
    parser.add_argument("--weights", nargs="+", type=float, default=[1.0], help="lambda_F values")
    parser.add_argument(
        "--variants", nargs="*", type=variant, default=[],
        help="runs trained again with other options: [name:]key=value[,key=value] (e.g. goal=last, epochs=100)",
    )  # fmt: skip
    parser.add_argument("--horizons", nargs="+", type=int, default=[1, 3], help="planner horizons, steps")
    parser.add_argument("--horizon-costs", nargs="+", default=["sum"], help="sum and/or final, for horizon > 1")
    parser.add_argument(
        "--checkpoints", nargs="+", default=["best"], help="checkpoints evaluated: best (lowest val InfoNCE), last, ..."
    )
    parser.add_argument("--task", required=True, help="the simulated task the runs are evaluated on (lmls eval --task)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--workers", type=int, default=2, help="evaluation processes")
    parser.add_argument("--work", type=Path, default=Path("runs/dynamics_weight"), help="runs and evaluations")
    parser.add_argument("--out", type=Path, default=Path("results/dynamics_weight.json"))
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    from lmls.evaluation.held_out import held_out_report
    from lmls.evaluation.statistics import paired_difference, seed_interval
    from lmls.evaluation.stop_rule import StopRuleConfig, run_stop_rule

    started = time.perf_counter()
    cells: dict[tuple, dict] = {}
    diagnostics = []
    plans = [(h, cost) for h in args.horizons for cost in (args.horizon_costs if h > 1 else ["sum"])]
    # the weights are variants named as the first results files named them (dyn1, dyn128), so their folders resume
    variants = [(f"dyn{w:g}", {"dynamics_weight": w}) for w in args.weights] + args.variants
    for run in args.runs:
        for label, options in variants:
            trained = retrained(run, label, options, args.work)
            report = held_out_report(trained / "checkpoints" / args.checkpoints[0])
            diagnostics.append({"run": str(run), "variant": label, "options": options, "rollout": report["rollout"],
                                "demo_rank_mean": report["demo_rank_mean"]})  # fmt: skip
            for kept, (horizon, cost) in itertools.product(args.checkpoints, plans):
                checkpoint = trained / "checkpoints" / kept
                name = f"{run.name}-{label}-h{horizon}" + (f"-{cost}" if horizon > 1 else "")
                name += "" if kept == "best" else f"-{kept}"
                out = args.work / "evals" / name
                evaluate = [str(checkpoint), "--task", args.task, "--split", "val", "--goal", "independent"]
                evaluate += ["--episodes", str(args.episodes), "--max-steps", str(args.max_steps)]
                evaluate += ["--horizon", str(horizon), "--horizon-cost", cost, "--workers", str(args.workers)]
                evaluate += ["--videos", "0", "--out", str(out), "--no-progress"]
                if not (out / "eval_info.json").is_file():
                    lmls(["eval", *evaluate], args.work / "logs" / f"{run.name}.log")
                info = json.loads((out / "eval_info.json").read_text())
                sweep = run_stop_rule(StopRuleConfig(evaluations=[out]))
                cell = cells.setdefault((label, kept, horizon, cost), {"runs": [], "options": options})
                records = info["records"]
                cell.setdefault("outcomes", {"success_end": [], "success_any": []})
                for key in ("success_end", "success_any"):
                    cell["outcomes"][key].append([int(r[key]) for r in records])
                cell["runs"].append({
                    "run": str(trained), "eval_dir": str(out), "command": "lmls " + shlex.join(info["argv"]),
                    "success_end": info["successes"], "success_any": info["successes_any"],
                    "stop_chosen": sweep.chosen.options(),
                    "success_end_with_stop": int(sweep.successes[sweep.best][0]),
                })  # fmt: skip
                print(f"{name}: {info['successes']}/{info['episodes']} end, {info['successes_any']} any", flush=True)

    def paired(row: dict, cell: dict, reference: dict | None, axis: str, against: object, same_runs: bool) -> None:
        """Adds `cell` minus `reference` (the same val starts and goals) to `row`, named by `axis`."""
        if reference is None or reference is cell:
            return
        row[f"paired_against_{axis}"] = against
        for key in ("success_end", "success_any"):
            a, b = np.array(cell["outcomes"][key]), np.array(reference["outcomes"][key])
            difference = paired_difference(a, b, same_runs=same_runs)
            row[f"paired_{axis}_{key}"] = {"difference": difference.estimate, "ci95": difference.as_list()}

    rows = []
    for (label, kept, horizon, cost), cell in cells.items():
        row = {"variant": label, "options": cell["options"], "checkpoint": kept, "horizon": horizon}
        row["horizon_cost"] = cost
        row["episodes"] = args.episodes
        for key in ("success_end", "success_any", "success_end_with_stop"):
            counts = [r[key] for r in cell["runs"]]
            interval = seed_interval(counts, [args.episodes] * len(counts))
            row[key] = {"per_seed": counts, "rate": interval.estimate, "ci95": interval.as_list()}
        # another variant is another trained run; another checkpoint or horizon is the same run evaluated again
        first = variants[0][0]
        paired(row, cell, cells.get((first, kept, horizon, cost)), "variant", first, same_runs=False)
        paired(row, cell, cells.get((label, args.checkpoints[0], horizon, cost)), "checkpoint",
               args.checkpoints[0], same_runs=True)  # fmt: skip
        if horizon > 1:
            paired(row, cell, cells.get((label, kept, 1, "sum")), "horizon", 1, same_runs=True)
        rows.append(row | {"runs": cell["runs"]})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "dynamics_weight",  # the script's first row kind; rows name their variant
        "split": "val",
        "goal": "independent",
        "success_rule": "success_end",
        "max_steps": args.max_steps,
        "machine": describe(),
        "wall_seconds": time.perf_counter() - started,
        "rows": rows,
        "held_out": diagnostics,
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
