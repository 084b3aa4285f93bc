"""How LMLS's success falls as the goal photo is taken further from where the demonstrator's camera stopped.

    python benchmarks/bench_goal_offset.py --results results/table1-stop --tasks push pick-place \
        --offsets 0 0.5 1 2 4 --episodes 20 --out results/goal_offset.json

For every LMLS run of the given tasks that the bench results folder records (each training seed), runs
`lmls eval CHECKPOINT --goal perturbed --goal-offset CM DEG` at each offset, the rotation proportional to the
translation (--degrees-per-cm, default 2: 4 cm with 8 degrees), on the same starts as the bench (its split;
its episode count, or the first --episodes of its starts). A run the bench evaluated with a stop test chosen
on the val starts (`--stop-rule val`) is evaluated with that same test. The goal scene is the scripted
expert's end state from the episode's own start, photographed from the wrist camera displaced by the offset
in a random direction. The bench's own independent-goal evaluation of the same runs is added as a point at
its measured mean camera offset. Writes --out (every evaluation's counts, per-seed rates and a seed-aware
interval, the commands and the machine) and a PNG beside it.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import time
from pathlib import Path

import numpy as np

from bench_levers import lmls  # a sibling script: python puts its folder on the path
from lmls.machine import describe


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=Path("results/table1"), help="a bench results folder")
    parser.add_argument("--tasks", nargs="+", default=["push", "pick-place"], help="suite task names")
    parser.add_argument("--offsets", nargs="+", type=float, default=[0.0, 0.5, 1.0, 2.0, 4.0], help="centimetres")
    parser.add_argument("--degrees-per-cm", type=float, default=2.0, help="rotation per cm of translation, degrees")
    parser.add_argument("--episodes", type=int, help="starts per evaluation (default: the bench's)")
    parser.add_argument("--workers", type=int, default=2, help="evaluation processes")
    parser.add_argument("--work", type=Path, default=Path("runs/goal_offset"), help="evaluation folders")
    parser.add_argument("--out", type=Path, default=Path("results/goal_offset.json"))
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    from lmls.evaluation.statistics import seed_interval

    record = json.loads((args.results / "results.json").read_text())
    config = record["config"]
    split, max_steps = config["split"], config["max_steps"]
    episodes = args.episodes or config["episodes"]
    rows = []
    started, eval_seconds = time.perf_counter(), 0.0
    for task in args.tasks:
        runs = sorted(
            (r for r in record["runs"] if r["method"] == "lmls" and r["task"] == task and "outcomes_end" in r),
            key=lambda r: r["seed"],
        )
        if not runs:
            raise SystemExit(f"{args.results}: no LMLS run of {task} under this protocol; run the bench first")
        sim_task = config["push_task"] if task == "push" else task  # as the bench's cells run it
        independent = {
            "task": task,
            "goal": "independent",
            "offset_cm": sum(r["goal_camera_offset_cm"] for r in runs) / len(runs),
            "per_seed": [r["success_end"] for r in runs],
            "episodes": runs[0]["episodes"],
            "outcomes_end": [r["outcomes_end"] for r in runs],
        }
        rows.append(independent)
        for centimetres in args.offsets:
            degrees = centimetres * args.degrees_per_cm
            per_seed, outcomes, commands = [], [], []
            for run in runs:
                stop = "-stop" if "stop_rule" in run else ""
                out = args.work / f"{task}-s{run['seed']}-{centimetres:g}cm-{degrees:g}deg-{split}-{episodes}{stop}"
                evaluate = [run["checkpoint"], "--task", sim_task, "--split", split, "--goal", "perturbed"]
                evaluate += ["--goal-offset", str(centimetres), str(degrees), "--episodes", str(episodes)]
                evaluate += ["--max-steps", str(max_steps), "--workers", str(args.workers), "--videos", "0"]
                evaluate += stop_options(run.get("stop_rule"))
                evaluate += ["--out", str(out), "--no-progress"]
                commands.append("lmls eval " + shlex.join(evaluate))
                if not (out / "eval_info.json").is_file():
                    lmls(["eval", *evaluate], args.work / "logs" / f"{task}.log")
                info = json.loads((out / "eval_info.json").read_text())
                per_seed.append(info["successes"])
                outcomes.append([bool(r["success_end"]) for r in info["records"]])
                eval_seconds += info["seconds"]
            rows.append(
                {
                    "task": task,
                    "goal": "perturbed",
                    "offset_cm": centimetres,
                    "offset_deg": degrees,
                    "per_seed": per_seed,
                    "episodes": episodes,
                    "outcomes_end": outcomes,
                    "commands": commands,
                }
            )
            print(f"{task} {centimetres:g} cm {degrees:g} deg: {per_seed} of {episodes}", flush=True)
    for row in rows:
        interval = seed_interval(row["per_seed"], [row["episodes"]] * len(row["per_seed"]))
        row |= {"rate": interval.estimate, "ci95": interval.as_list()}
    differences = []  # each offset and the independent goal against the 0 cm photo, where 0 cm was run
    if 0 in args.offsets:
        differences = [difference(rows, task, offset) for task in args.tasks for offset in args.offsets if offset]
        differences += [difference(rows, task, None) for task in args.tasks]
    for row in differences:
        print(
            f"{row['task']}: {row['versus']} minus 0 cm, {row['starts']} starts: {100 * row['difference']:+.0f} "
            f"points ({100 * row['ci95'][0]:+.0f} to {100 * row['ci95'][1]:+.0f}), {row['verdict']}"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "benchmark": "goal_offset",
        "results": str(args.results),
        "split": split,
        "success_rule": "success_end",
        "max_steps": max_steps,
        "machine": describe(),
        "wall_seconds": time.perf_counter() - started,
        "evaluation_seconds": eval_seconds,
        "rows": rows,
        "paired_versus_0cm": differences,
    }
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    plot(rows, args.out.with_suffix(".png"), split, args.degrees_per_cm)
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


def difference(rows: list[dict], task: str, offset: float | None) -> dict:
    """The paired difference in success_end between the goal photo at `offset` cm (None: the independent
    demonstration's goal) and at 0 cm, for the same runs on the same starts (the first starts both ran)."""
    from lmls.evaluation.statistics import paired_difference, verdict

    (zero,) = [r for r in rows if r["task"] == task and r["goal"] == "perturbed" and r["offset_cm"] == 0]
    if offset is None:
        (other,) = [r for r in rows if r["task"] == task and r["goal"] == "independent"]
        name = f"independent goal ({other['offset_cm']:.1f} cm)"
    else:
        (other,) = [r for r in rows if r["task"] == task and r["goal"] == "perturbed" and r["offset_cm"] == offset]
        name = f"{offset:g} cm, {other['offset_deg']:g} deg"
    starts = min(zero["episodes"], other["episodes"])
    a = np.array([o[:starts] for o in other["outcomes_end"]])
    b = np.array([o[:starts] for o in zero["outcomes_end"]])
    interval = paired_difference(a, b, same_runs=True)  # the same trained runs on both sides
    return {
        "task": task,
        "versus": name,
        "starts": starts,
        "difference": interval.estimate,
        "ci95": interval.as_list(),
        "verdict": verdict(interval, min(len(a), len(b))),
    }


def stop_options(rule: dict | None) -> list[str]:
    """The `lmls eval` options of the stop test the bench chose for a run on the val starts (none without)."""
    if rule is None:
        return []
    options = [("--stop-distance", rule["stop_distance"]), ("--stop-patience", rule["stop_patience"])]
    options.append(("--stop-rise", rule["stop_rise"]))
    return [part for name, value in options if value is not None for part in (name, repr(value))]


def plot(rows: list[dict], path: Path, split: str, degrees_per_cm: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for task in dict.fromkeys(r["task"] for r in rows):
        curve = [r for r in rows if r["task"] == task and r["goal"] == "perturbed"]
        curve.sort(key=lambda r: r["offset_cm"])
        xs = [r["offset_cm"] for r in curve]
        line = ax.plot(xs, [100 * r["rate"] for r in curve], marker="o", label=f"{task}: perturbed goal photo")[0]
        low, high = [100 * r["ci95"][0] for r in curve], [100 * r["ci95"][1] for r in curve]
        ax.fill_between(xs, low, high, alpha=0.2, color=line.get_color())
        (point,) = [r for r in rows if r["task"] == task and r["goal"] == "independent"]
        ax.errorbar(
            [point["offset_cm"]],
            [100 * point["rate"]],
            yerr=[[100 * (point["rate"] - point["ci95"][0])], [100 * (point["ci95"][1] - point["rate"])]],
            marker="s",
            capsize=3,
            linestyle="none",
            color=line.get_color(),
            label=f"{task}: independent demonstration's goal",
        )
    ax.set(
        xlabel=f"goal camera offset from the demonstrator's end pose (cm, with {degrees_per_cm:g}° per cm)",
        ylabel=f"LMLS success_end on the {split} starts (%)",
        ylim=(0, 100),
    )
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
