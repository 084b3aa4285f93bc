"""How an LMLS checkpoint scores the demonstrations its own training run held out (no simulator).

`lmls eval --held-out` and `benchmarks/bench_planner_offline.py`. On the episodes the run's training split
held out for validation, with each episode's last frame as the goal image (as in evaluation):

- the learned distance along each demonstration: cos(i_t, i_g) at 0, 20, ..., 100% of the episode (mean over
  episodes), the share of steps at which it rises towards the goal (cos_rises), and the largest dip on the way
  (bump: how far cos falls below the best value reached before it, in cosine units; 0 for a monotone curve),
  as the mean over episodes and per episode;
- demo_rank: the share of the planner's candidates that F scores better than the demonstrated action at each
  demonstrated state (0: the demonstrated action is the planner's pick);
- translation_agreement: the cosine between the translation the planner picks at a demonstrated state and the
  demonstrated one, also by the gripper's label there (open, closed), beside a random candidate's
  (translation_agreement_chance);
- predicted_next_cos and next_cos: the mean cosine between F(i_t, a_t) and the real i_{t+1}, and between
  i_t and i_{t+1};
- rollout, per horizon k (1, 2, 3, 5): F applied k times along the demonstrated actions, its mean cosine to the
  real i_{t+k} (predicted_cos) beside i_t's (current_cos), and sequence_rank: the share of random k-step
  candidate sequences, rolled out the same way, that F places nearer the real i_{t+k} than the demonstrated
  sequence (0: F picks the sequence that happened; 0.5: chance), and plan_agreement: the cosine between the
  demonstrated translation and the first action of the random sequence the horizon-k planner would execute
  (the episode's last frame the goal), by its sum and by its final cost (`--horizon-cost`). This is what the
  horizon > 1 planner relies on.

High agreement on the demonstrations with low closed-loop success says the failure is off the demonstrated
states; a distance that dips on the way says a greedy planner must first move away from the goal.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["end_states", "held_out_report"]


def held_out_report(checkpoint: Path) -> dict[str, object]:
    """The held-out demonstrations of the checkpoint's run, scored as the module says."""
    import torch

    from lmls.control.neighbour_planner import embedded_transitions
    from lmls.data.dataset import EpisodeDataset
    from lmls.models.checkpoint import load_checkpoint, migrate_config

    model, candidates, saved = load_checkpoint(checkpoint)
    index, now, after = embedded_transitions(model, saved, torch.device("cpu"), held_out=True)
    run = migrate_config(saved["config"], "lmls")["run"]
    with EpisodeDataset(run["dataset"], stride=int(run["stride"]), progress=False) as ds:
        gripper = {int(e): ds.gripper_labels(int(e)) for e in np.unique(index.episode)}
    cos = torch.nn.functional.cosine_similarity
    ranks, agreement, phases, chance, rises, bumps, curves = [], [], [], [], [], [], []
    with torch.no_grad():
        actions = torch.from_numpy(index.actions)
        candidate_features = model.dynamics.action_features(candidates)
        demo_predicted = model.dynamics(now, actions)
        predicted_next_cos = float(cos(demo_predicted, after, dim=1).mean())
        next_cos = float(cos(now, after, dim=1).mean())
        unit_candidates = torch.nn.functional.normalize(candidates[:, :3], dim=1)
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
            bumps.append(float(np.max(np.maximum.accumulate(curve) - curve)))
            curves.append(np.interp(np.linspace(0, 1, 6), np.linspace(0, 1, len(curve)), curve))
        rollout = _rollout(model.dynamics, index.episode, now, after, actions, candidates, candidate_features)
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
        "bump_mean": float(np.mean(bumps)),
        "bumps": [round(b, 4) for b in bumps],
        "cos_to_goal": [round(float(v), 3) for v in np.mean(curves, 0)],
        "predicted_next_cos": predicted_next_cos,
        "next_cos": next_cos,
        "rollout": rollout,
    }


def _by_phase(agreement: np.ndarray, phases: np.ndarray) -> dict[str, dict[str, float]]:
    named = {"open": phases == 0, "closed": phases == 1}
    return {
        name: {"transitions": int(m.sum()), "mean": float(agreement[m].mean())} for name, m in named.items() if m.any()
    }


def end_states(records: list[dict]) -> dict[str, dict[str, float]]:
    """Closed-loop episodes grouped by outcome (success_end; failures holding the object or not, by Meta-World's
    final grasp_success), with the median learned distance at the last step and object-to-target distance."""
    groups: dict[str, list[dict]] = {}
    for record in records:
        held = record.get("final_info", {}).get("grasp_success")
        if record["success_end"]:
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


def _rollout(dynamics, episodes, now, after, actions, candidates, candidate_features, horizons=(1, 2, 3, 5),
             sequences=256):  # fmt: skip
    """The `rollout` entry: F composed k times along each demonstrated k-step window (module docstring)."""
    import torch

    generator = torch.Generator().manual_seed(0)
    action_features = dynamics.action_features(actions)
    unit = torch.nn.functional.normalize
    report = {}
    for k in horizons:
        predicted_cos, current_cos, ranks, agree = [], [], [], {"sum": [], "final": []}
        for episode in np.unique(episodes):
            rows = np.flatnonzero(episodes == episode)
            window = np.arange(max(len(rows) - k + 1, 0))
            if not len(window):
                continue
            starts = rows[window]
            goal = after[rows[-1]]  # the episode's last frame
            state = now[starts]
            drawn = torch.randint(0, len(candidate_features), (len(starts), sequences, k), generator=generator)
            rolled = now[starts][:, None, :].expand(-1, sequences, -1)
            total = torch.zeros(len(starts), sequences)
            for step in range(k):
                state = dynamics.forward_features(state, action_features[rows[window + step]])
                rolled = dynamics.forward_features(rolled, candidate_features[drawn[:, :, step]])
                total -= rolled @ goal
            real = after[rows[window + k - 1]]
            truth = (state * real).sum(1)
            predicted_cos += truth.tolist()
            current_cos += (now[starts] * real).sum(1).tolist()
            ranks += (torch.einsum("bsd,bd->bs", rolled, real) > truth[:, None]).float().mean(1).tolist()
            demonstrated = unit(actions[starts, :3], dim=1)
            for cost, scores in (("sum", total), ("final", -(rolled @ goal))):
                first = drawn[torch.arange(len(starts)), scores.argmin(1), 0]
                agree[cost] += (unit(candidates[first, :3], dim=1) * demonstrated).sum(1).tolist()
        if predicted_cos:
            report[str(k)] = {
                "windows": len(predicted_cos),
                "predicted_cos": float(np.mean(predicted_cos)),
                "current_cos": float(np.mean(current_cos)),
                "sequence_rank": float(np.mean(ranks)),
                "plan_agreement": {cost: float(np.mean(values)) for cost, values in agree.items()},
            }
    return report
