"""Whether a faster encoder path decides as the fp32 reference does: on recorded states, and closed loop.

    python benchmarks/bench_encoder_decisions.py runs/demo/run/checkpoints/best --task push-correct \
        --paths traced channels-last compile bf16 int8 --episodes 20 --out results/encoder_decisions.json

1. Recorded states: the checkpoint's LMLS planner with the eager fp32 trunk (the reference) runs
   --states-episodes episodes from the val starts; every --every-th state it visits is kept with its goal image.
2. On those states, each path of --paths (`lmls eval --encoder`) encodes the image and the goal and plans:
   the fraction of states where it chooses the same candidate and the same gripper command as eager, the
   cosine between its embeddings and eager's, the trunk features' largest relative error, and for the states
   where the choice differs, how far apart eager scores the two choices (a near tie is a harmless change).
   Each path's median encoder latency on one image is timed on the same states, in this process.
3. Closed loop (--episodes > 0): `lmls eval CHECKPOINT --encoder PATH` for eager and each path on the same val
   starts and goals; the paired difference of success_end against eager with its bootstrap interval
   (`lmls.evaluation.statistics.paired_difference`).

The rule for a default: the same choice on at least 99% of states, or closed-loop success shown not lower (the
paired interval's lower end at or above zero; an interval that merely holds zero is too few episodes to say).
Writes --out (every number, the commands and the machine).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def record_states(checkpoint: Path, task_name: str, episodes: int, every: int, max_steps: int) -> list[tuple]:
    """(image, goal image) of every `every`-th state the eager reference visits on the first val starts."""
    from lmls.control.config import PlannerConfig
    from lmls.control.loading import load_controller
    from lmls.envs.metaworld_tasks import make_sim_task
    from lmls.envs.starts import SPLIT_SEEDS, Split, episode_seed
    from lmls.evaluation.goal_images import GoalImage
    from lmls.evaluation.rollout import checkpoint_camera, run_episode
    from lmls.models.checkpoint import load_checkpoint_config

    controller = load_controller(checkpoint, "lmls", PlannerConfig(encoder="eager"))
    task = make_sim_task(task_name, checkpoint_camera(load_checkpoint_config(checkpoint)))
    states = []
    try:
        for k in range(episodes):
            task.select_expert(k)
            view: dict = {}
            seed = episode_seed(SPLIT_SEEDS[Split.VAL], k)
            run_episode(task, controller, seed, max_steps, goal_kind=GoalImage.INDEPENDENT, view=view)
            states += [(step["image"], view["goal"]) for step in view["steps"][::every]]
    finally:
        task.close()
    return states


def decisions(checkpoint: Path, path: str, states: list[tuple]) -> dict[str, object]:
    """What the planner with trunk path `path` chooses on every state, its embeddings and features, and its
    median trunk latency on one image."""
    import torch

    from lmls.control.config import PlannerConfig
    from lmls.control.gripper_rule import GripperRule
    from lmls.control.lmls_planner import LMLSController

    controller = LMLSController.from_pretrained(checkpoint, PlannerConfig(encoder=path))
    candidates, grippers, embeddings, features, scores, ms = [], [], [], [], [], []
    with torch.no_grad():
        for image, goal_image in states:
            started = time.perf_counter()
            embedding, feature = controller.encode(image)
            ms.append(1000 * (time.perf_counter() - started))
            goal = controller.goal_embedding(goal_image)
            best, _ = controller.plan(embedding, goal)
            info: dict = {}
            logits = functools.partial(controller.model.gripper_logits, feature)  # G's, also for a constant run
            close = GripperRule().decide(logits, controller.config.gripper_threshold, info)
            candidates.append(best)
            grippers.append(bool(close))
            embeddings.append(embedding[0].numpy())
            features.append(feature[0].numpy())
            scores.append(controller.scores(embedding, goal).numpy())
    return {
        "candidates": np.array(candidates),
        "grippers": np.array(grippers),
        "embeddings": np.stack(embeddings),
        "features": np.stack(features),
        "scores": np.stack(scores),
        "median_encoder_ms": float(np.median(ms)),
    }


def compare(path: str, ours: dict, reference: dict) -> dict[str, object]:
    """Agreement of `ours` with the eager reference's decisions on the same states."""
    same = ours["candidates"] == reference["candidates"]
    cosine = (ours["embeddings"] * reference["embeddings"]).sum(1)  # both unit vectors
    error = np.abs(ours["features"] - reference["features"]).max(1) / np.abs(reference["features"]).max(1)
    rows = np.flatnonzero(~same)
    gaps = (
        reference["scores"][rows, ours["candidates"][rows]] - reference["scores"][rows, reference["candidates"][rows]]
    )
    import torch

    from lmls.models.encoder import available_path

    return {
        "path": path,
        "runs_as": available_path(path, torch.device("cpu")),  # bf16 without bf16 instructions: channels-last
        "states": int(same.size),
        "same_candidate": float(same.mean()),
        "same_gripper": float((ours["grippers"] == reference["grippers"]).mean()),
        "embedding_cosine_min": float(cosine.min()),
        "embedding_cosine_mean": float(cosine.mean()),
        "feature_max_relative_error": float(error.max()),
        "changed_choice_eager_gap_median": float(np.median(gaps)) if rows.size else 0.0,
        "changed_choice_eager_gap_max": float(gaps.max()) if rows.size else 0.0,
        "median_encoder_ms": ours["median_encoder_ms"],
        "speed_over_eager": reference["median_encoder_ms"] / ours["median_encoder_ms"],
    }


def closed_loop(checkpoint: Path, task: str, path: str, episodes: int, max_steps: int, work: Path) -> dict:
    """`lmls eval` with this encoder path on the val starts (reused when its folder is complete)."""
    out = work / f"eval-{path}-{episodes}"
    command = [
        *(sys.executable, "-m", "lmls", "eval", str(checkpoint), "--task", task, "--split", "val"),
        *("--goal", "independent", "--episodes", str(episodes), "--max-steps", str(max_steps)),
        *("--encoder", path, "--videos", "0", "--no-progress", "--out", str(out)),
    ]
    if not (out / "eval_info.json").is_file():
        subprocess.run(command, check=True)
    info = json.loads((out / "eval_info.json").read_text())
    return {
        "path": path,
        "command": shlex.join(["lmls", *command[3:]]),
        "successes": info["successes"],
        "episodes": info["episodes"],
        "outcomes_end": [int(r["success_end"]) for r in info["records"]],
        "seconds": info["seconds"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="an LMLS checkpoint or run folder")
    parser.add_argument("--task", default="push", help="the simulated task it was trained on (lmls eval --task)")
    parser.add_argument(
        "--paths",
        nargs="+",
        default=["traced", "channels-last", "compile", "bf16", "int8"],
        help="encoder paths compared with eager (lmls eval --encoder)",
    )
    parser.add_argument("--states-episodes", type=int, default=5, help="val episodes whose states are recorded")
    parser.add_argument("--every", type=int, default=2, help="keep every this-many-th visited state")
    parser.add_argument("--max-steps", type=int, default=150, help="controller steps per episode")
    parser.add_argument("--episodes", type=int, default=20, help="closed-loop val episodes per path (0: none)")
    parser.add_argument("--closed-loop-paths", nargs="*", default=None, help="paths run closed loop (default: --paths)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--work", type=Path, default=Path("runs/encoder_decisions"), help="evaluation folders")
    parser.add_argument("--out", type=Path, default=Path("results/encoder_decisions.json"))
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch

    from lmls.evaluation.statistics import paired_difference, wilson_interval

    sys.stdout.reconfigure(line_buffering=True)  # progress shows while the closed-loop evaluations run
    from lmls.machine import describe

    if args.threads:
        torch.set_num_threads(args.threads)
    started = time.perf_counter()
    states = record_states(args.checkpoint, args.task, args.states_episodes, args.every, args.max_steps)
    reference = decisions(args.checkpoint, "eager", states)
    offline = [compare(path, decisions(args.checkpoint, path, states), reference) for path in args.paths]
    for row in offline:
        print(
            f"{row['path']:>14}: same candidate {row['same_candidate']:.1%} of {row['states']} states, same gripper "
            f"{row['same_gripper']:.1%}, cosine >= {row['embedding_cosine_min']:.6f}, encoder "
            f"{row['median_encoder_ms']:.1f} ms ({row['speed_over_eager']:.2f}x eager)"
        )
    loop = []
    if args.episodes:
        paths = args.paths if args.closed_loop_paths is None else args.closed_loop_paths
        base = closed_loop(args.checkpoint, args.task, "eager", args.episodes, args.max_steps, args.work)
        loop.append(base | {"ci95": list(wilson_interval(base["successes"], base["episodes"]))})
        for path in paths:
            row = closed_loop(args.checkpoint, args.task, path, args.episodes, args.max_steps, args.work)
            difference = paired_difference(np.array([row["outcomes_end"]]), np.array([base["outcomes_end"]]))
            row |= {
                "ci95": list(wilson_interval(row["successes"], row["episodes"])),
                "minus_eager": difference.estimate,
                "minus_eager_ci95": difference.as_list(),
                "not_lower": difference.low >= 0,  # the interval shows it is not lower, not only "not shown lower"
            }
            loop.append(row)
            print(
                f"{path:>14}: {row['successes']}/{row['episodes']} closed loop against eager's "
                f"{base['successes']}/{base['episodes']}, paired difference {100 * difference.estimate:+.0f} points "
                f"({100 * difference.low:+.0f} to {100 * difference.high:+.0f})"
            )
    for row in offline:
        closed = next((r for r in loop if r["path"] == row["path"]), None)
        row["meets_rule"] = row["same_candidate"] >= 0.99 or bool(closed and closed["not_lower"])
    record = {
        "benchmark": "encoder_decisions",
        "machine": describe(),
        "command": shlex.join(["python", *sys.argv]),
        "checkpoint": str(args.checkpoint),
        "task": args.task,
        "split": "val",
        "goal": "independent",
        "threads": torch.get_num_threads(),
        "reference": {"path": "eager", "median_encoder_ms": reference["median_encoder_ms"]},
        "offline": offline,
        "closed_loop": loop,
        "seconds": time.perf_counter() - started,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
