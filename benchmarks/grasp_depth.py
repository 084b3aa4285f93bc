"""How deep each traced evaluation's grasps closed on the object, and whether they held it.

    python benchmarks/grasp_depth.py runs/levers34/patience/s{0,1,2}-*-patience2 --out results/grasp-depth.json

Every folder is an `lmls eval --trace` evaluation. For each, `lmls.evaluation.lifts.summarise_lifts` counts the
episodes that lifted the object, held it and dropped it, with the hand's height above the object at the lift
for each group (smaller: the fingers closed lower). The JSON holds one summary per folder and the machine.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lmls.evaluation.lifts import summarise_lifts
from lmls.machine import describe


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("evals", nargs="+", type=Path, help="lmls eval --trace folders")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    result: dict = {"benchmark": "grasp_depth", "machine": describe(), "evals": {}}
    for folder in args.evals:
        records = json.loads((folder / "eval_info.json").read_text())["records"]
        if any("trace" not in r for r in records):
            raise SystemExit(f"{folder}: evaluated without --trace; nothing to read the grasps from")
        result["evals"][str(folder)] = summarise_lifts(records)
    for folder, summary in result["evals"].items():
        held, fell = summary["hand_above_object_held_m"], summary["hand_above_object_fell_m"]
        print(
            f"{folder}: lifted {summary['lifted']}/{summary['episodes']}, held {summary['held']} "
            f"(median {held and round(held['median'], 3)} m), fell {summary['fell']} "
            f"(median {fell and round(fell['median'], 3)} m)"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
