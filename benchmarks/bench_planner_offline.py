"""How the LMLS planner scores the held-out demonstrations of its own training run (no simulator).

    python benchmarks/bench_planner_offline.py runs/bench/runs/<run>/checkpoints/best [...] \
        --out results/bench_planner_offline.json

Each checkpoint's row is `lmls.evaluation.held_out.held_out_report` (also `lmls eval --held-out`): on the
episodes its training split held out, the learned distance along each demonstration (its rises, its largest
dip, its curve), where F ranks the demonstrated action among the candidates, and how well the planner's pick
agrees with the demonstrated translation, by gripper phase.

With --evals (the `lmls eval` folders of the same checkpoints, in the same order), each
row also gives the closed-loop end states by outcome: how many episodes succeeded, failed
holding the object (Meta-World's final grasp_success) and failed without it, with the
median learned distance d(i_T, i_g) at the last step and the median object-to-target
distance. A failure that ends as close to the goal by d as the successes do is a state
the distance cannot tell from the goal.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lmls.evaluation.held_out import end_states, held_out_report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+", type=Path, help="LMLS checkpoints or run folders")
    parser.add_argument("--evals", nargs="*", type=Path, default=[], help="their `lmls eval` folders, in order")
    parser.add_argument("--out", type=Path, default=Path("results/bench_planner_offline.json"))
    args = parser.parse_args()
    if args.evals and len(args.evals) != len(args.checkpoints):
        parser.error(f"--evals names {len(args.evals)} folders for {len(args.checkpoints)} checkpoints; give one each")
    rows = []
    for checkpoint, eval_dir in zip(args.checkpoints, args.evals or [None] * len(args.checkpoints), strict=True):
        row = held_out_report(checkpoint)
        if eval_dir is not None:
            row["eval_dir"] = str(eval_dir)
            row["end_states"] = end_states(json.loads((eval_dir / "eval_info.json").read_text())["records"])
        rows.append(row)
        print(
            f"{row['dataset']}: demo action ranked {row['demo_rank_mean']:.3f} (mean fraction better), "
            f"translation agreement {row['translation_agreement_mean']:.3f}, real distance falls at "
            f"{row['cos_rises']:.0%} of demo steps, cos to goal {row['cos_to_goal']}, "
            f"cos(F(i, a), i') {row['predicted_next_cos']:.3f} against cos(i, i') {row['next_cos']:.3f}"
        )
        phases = ", ".join(
            f"{k} {v['mean']:.3f} ({v['transitions']})" for k, v in row["translation_agreement_by_phase"].items()
        )
        print(f"  agreement by gripper phase: {phases}; a random candidate: {row['translation_agreement_chance']:.3f}")
        for name, group in row.get("end_states", {}).items():
            print(
                f"  {name}: {group['episodes']} episodes, median d(i_T, i_g) {group['median_final_distance']:.3f}, "
                f"object {group['median_obj_to_target']:.3f} m from the target"
            )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"runs": rows}, indent=2) + "\n")
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
