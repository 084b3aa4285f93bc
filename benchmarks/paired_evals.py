"""The paired difference between two sets of `lmls eval` folders evaluated on the same starts and goals.

    python benchmarks/paired_evals.py runs/bench/evals/pick-place-100-lmls-pretrain-s{0,1,2}-* \
        --versus runs/horizon/evals/pick-place-100-128px-tilt15-lmls-s{0,1,2}-*-dyn1-h1 \
        --label "human-like minus scripted-expert demonstrations" --out results/mixed/pick-place-val/versus-expert.json

Each side is one evaluation per training run (seed order). Both sides must hold the same episodes' seeds (the
same starts and goal images), which the script checks. `--same-runs` says both sides are the same trained runs
evaluated two ways (then the runs are resampled once for both); otherwise each side's runs are resampled
separately (lmls.evaluation.statistics.paired_difference). The JSON holds each side's per-run counts, the
difference with its 95% interval for success_end and success_any, the folders and the machine. Where the first
side's evaluations ran with --true-dynamics, the JSON also pools how F ranked their executed candidates
(lmls.evaluation.oracle.summarise_fits), per run and over all runs.

`--stop held-out` (and `--versus-stop held-out`) scores a side's success_end under a stop test instead of at the
step limit: each half of the starts under the test `lmls stop-rule` chooses on the other half of that side's
evaluations (lmls.evaluation.stop_rule.cross_fit, 2 folds), so no episode is scored under a test chosen on it.
success_any does not depend on a stop and is paired as it is.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from lmls.evaluation.oracle import summarise_fits
from lmls.evaluation.statistics import paired_difference
from lmls.evaluation.stop_rule import cross_fit, read_evaluation
from lmls.machine import describe


def records(folders: list[Path]) -> list[list[dict]]:
    """Each folder's per-episode records (its eval_info.json)."""
    return [json.loads((folder / "eval_info.json").read_text())["records"] for folder in folders]


def outcomes(runs: list[list[dict]], key: str) -> np.ndarray:
    """(runs x episodes) 0/1 outcomes under `key`."""
    return np.array([[int(r[key]) for r in run] for run in runs])


def held_out_stop(folders: list[Path]) -> tuple[np.ndarray, dict]:
    """(runs x episodes) success_end of the folders' episodes under the stop test chosen on the other fold of the
    starts, and the cross-fit's record without its outcomes."""
    read = [read_evaluation(folder) for folder in folders]  # refuses test-split and stopped evaluations
    held = cross_fit([evaluation for evaluation, _ in read], str(read[0][1]["task"]), 2)
    return np.array(held.pop("outcomes")), held


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("evals", nargs="+", type=Path, help="lmls eval folders of the method compared")
    parser.add_argument("--versus", nargs="+", type=Path, required=True, help="lmls eval folders compared against")
    parser.add_argument("--same-runs", action="store_true", help="both sides are the same trained runs")
    parser.add_argument("--label", default="", help="what the difference is, for the JSON")
    stops = ("none", "held-out")
    parser.add_argument(
        "--stop", choices=stops, default="none", help="success_end at the step limit or under a held-out stop"
    )
    parser.add_argument("--versus-stop", choices=stops, default="none", help="the same for the --versus side")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    result: dict = {
        "benchmark": "paired_evals",
        "label": args.label,
        "machine": describe(),
        "same_runs": args.same_runs,
        "evals": [str(p) for p in args.evals],
        "versus": [str(p) for p in args.versus],
        "stop": args.stop,
        "versus_stop": args.versus_stop,
    }
    ours_runs, their_runs = records(args.evals), records(args.versus)
    seeds = [[int(r["seed"]) for r in run] for run in ours_runs + their_runs]
    if any(run != seeds[0] for run in seeds):
        raise SystemExit("the evaluations do not share their episodes' seeds: not the same starts")
    for key in ("success_end", "success_any"):
        ours, theirs = outcomes(ours_runs, key), outcomes(their_runs, key)
        if key == "success_end" and args.stop == "held-out":
            ours, result["stop_cross_fit"] = held_out_stop(args.evals)
        if key == "success_end" and args.versus_stop == "held-out":
            theirs, result["versus_stop_cross_fit"] = held_out_stop(args.versus)
        difference = paired_difference(ours, theirs, same_runs=args.same_runs)
        result[key] = {
            "per_run": ours.sum(1).tolist(),
            "versus_per_run": theirs.sum(1).tolist(),
            "episodes": ours.shape[1],
            "difference": difference.estimate,
            "ci95": difference.as_list(),
        }
        print(
            f"{key}: {result[key]['per_run']} against {result[key]['versus_per_run']} of {ours.shape[1]}, "
            f"{100 * difference.estimate:+.0f} points ({100 * difference.low:+.0f} to {100 * difference.high:+.0f})"
        )
    if all("true_dynamics" in r for run in ours_runs for r in run):
        per_run = [[r["true_dynamics"] for r in run] for run in ours_runs]
        pooled = summarise_fits([episode for run in per_run for episode in run])
        result["true_dynamics_fit"] = {"pooled": pooled, "per_run": [summarise_fits(run) for run in per_run]}
        for phase, fit in pooled.items():
            if fit["steps"]:
                rho = "none" if fit["rank_correlation"] is None else f"{fit['rank_correlation']:.2f}"
                print(
                    f"F against the reached images, {phase}: {fit['steps']} steps, rho {rho}, "
                    f"picks the best in {fit['picks_best']:.0%}, regret {fit['regret']:.4f}"
                )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
