"""How the LMLS planner scores the held-out demonstrations of its own training run (no simulator).

    python benchmarks/bench_planner_offline.py runs/bench/runs/<run>/checkpoints/best [...] \
        --out results/bench_planner_offline.json

For each checkpoint, on the episodes its training split held out for validation,
with the goal image each episode's last frame (as in evaluation):
- demo_rank: the fraction of the planner's candidate actions that F scores better than
  the demonstrator's action at each demo state (0: the demo's action is the planner's pick);
- translation_agreement: cosine between the translation of the candidate the planner
  picks at a demo state and the demonstrator's translation there, also split by the
  gripper's label at that state (open / closed: before and while carrying, on pick-place),
  beside translation_agreement_chance, the mean cosine of a candidate drawn at random;
- cos_rises: the fraction of demo steps at which the real cos(i_t, i_g) rises (the distance falls);
- cos_to_goal: cos(i_t, i_g) at 0, 20, ..., 100% of each episode, averaged;
- predicted_next_cos / next_cos: the mean cosine between F(i_t, a_t) and the real i_{t+1}, and
  between i_t and i_{t+1} (how far F's predictions sit from real embeddings: InfoNCE only
  asks F to rank the true next frame above the negatives, so the planner's predicted
  distances compare candidates with each other, not with real distances).
High agreement on the demonstrations with a low closed-loop success says the failure is
off the demonstrated states (compounding error), not the planner's choice on them.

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

import numpy as np


def measure(checkpoint: Path) -> dict[str, object]:
    import torch

    from lmls.control.neighbour_planner import embedded_transitions
    from lmls.data.dataset import EpisodeDataset
    from lmls.models.checkpoint import load_checkpoint, migrate_config

    model, candidates, saved = load_checkpoint(checkpoint)
    index, now, after = embedded_transitions(model, saved, torch.device("cpu"), held_out=True)
    run = migrate_config(saved["config"], "lmls")["run"]
    with EpisodeDataset(run["dataset"], stride=int(run["stride"]), progress=False) as ds:
        gripper = {int(e): ds.gripper_labels(int(e)) for e in np.unique(index.episode)}
    with torch.no_grad():
        actions = torch.from_numpy(index.actions)
        candidate_features = model.dynamics.action_features(candidates)
        demo_predicted = model.dynamics(now, actions)
        cos = torch.nn.functional.cosine_similarity
        predicted_next_cos = float(cos(demo_predicted, after, dim=1).mean())
        next_cos = float(cos(now, after, dim=1).mean())
        unit_candidates = torch.nn.functional.normalize(candidates[:, :3], dim=1)
        ranks, agreement, phases, chance, rises, curves = [], [], [], [], [], []
        for episode in np.unique(index.episode):
            rows = np.flatnonzero(index.episode == episode)
            goal = after[rows[-1]]  # the episode's last frame
            scores = model.dynamics.forward_candidates(now[rows], candidate_features) @ goal  # (T, N)
            demo = demo_predicted[rows] @ goal  # (T,)
            ranks += (scores > demo[:, None]).float().mean(1).tolist()
            picked = candidates[scores.argmax(1)][:, :3]
            agreement += cos(picked, actions[rows, :3], dim=1).tolist()
            phases += gripper[int(episode)][: len(rows)].tolist()  # the label at each transition's first frame
            demo_unit = torch.nn.functional.normalize(actions[rows, :3], dim=1)
            chance += (demo_unit @ unit_candidates.T).mean(1).tolist()
            curve = np.append((now[rows] @ goal).numpy(), 1.0)
            rises.append(float(np.mean(np.diff(curve) > 0)))
            curves.append(np.interp(np.linspace(0, 1, 6), np.linspace(0, 1, len(curve)), curve))
    return {
        "checkpoint": str(checkpoint),
        "dataset": str(run["dataset"]),
        "held_out_episodes": len(np.unique(index.episode)),
        "transitions": len(index),
        "demo_rank_mean": float(np.mean(ranks)),
        "demo_rank_median": float(np.median(ranks)),
        "translation_agreement_mean": float(np.mean(agreement)),
        "translation_agreement_by_phase": _by_phase(np.array(agreement), np.array(phases)),
        "translation_agreement_chance": float(np.mean(chance)),
        "cos_rises": float(np.mean(rises)),
        "cos_to_goal": [round(float(v), 3) for v in np.mean(curves, 0)],
        "predicted_next_cos": predicted_next_cos,
        "next_cos": next_cos,
    }


def _by_phase(agreement: np.ndarray, phases: np.ndarray) -> dict[str, dict[str, float]]:
    named = {"open": phases == 0, "closed": phases == 1}
    return {
        name: {"transitions": int(m.sum()), "mean": float(agreement[m].mean())} for name, m in named.items() if m.any()
    }


def end_states(eval_dir: Path) -> dict[str, dict[str, float]]:
    """Closed-loop episodes of an `lmls eval` folder grouped by outcome, with median end distances."""
    records = json.loads((eval_dir / "eval_info.json").read_text())["records"]
    groups: dict[str, list[dict]] = {}
    for record in records:
        held = record.get("final_info", {}).get("grasp_success")
        if record["success"]:
            name = "success"
        elif held is None:  # a task without a grasp
            name = "failure"
        else:
            name = "failure_holding" if held else "failure_not_holding"
        groups.setdefault(name, []).append(record)
    return {
        name: {
            "episodes": len(group),
            "median_final_distance": float(np.median([r["final_distance"] for r in group])),
            "median_obj_to_target": float(
                np.median([r.get("final_info", {}).get("obj_to_target", np.nan) for r in group])
            ),
        }
        for name, group in sorted(groups.items())
    }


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
        row = measure(checkpoint)
        if eval_dir is not None:
            row["eval_dir"] = str(eval_dir)
            row["end_states"] = end_states(eval_dir)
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
