"""How fast the command line answers: `lmls --help` and `lmls <command> --help`, each in a fresh process.

    python benchmarks/bench_cli.py --out results/bench_cli.json

Each command's help is run `--repeats` times as `python -m lmls ... --help`, alternating the commands so
they share the machine's load; the JSON holds, per command, the median and the slowest wall time, the
median peak RSS (ru_maxrss of the child), and which heavy modules (torch, mujoco, metaworld, pycolmap, cv2)
the help imported, with the machine it ran on. Compare commands with each other, not across machines.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from lmls.machine import describe

COMMANDS = [
    [],
    ["collect"],
    ["inspect"],
    ["train"],
    ["train", "--method", "bc"],
    ["train", "--method", "iql"],
    ["pretrain"],
    ["eval"],
    ["bench"],
    ["demo"],
    ["label"],
    ["calibrate"],
    ["run"],
    ["sfm"],
    ["import", "official"],
    ["import", "frames"],
    ["import", "lerobot"],
]
HEAVY = ("torch", "mujoco", "metaworld", "pycolmap", "cv2")
PROBE = (
    "import json, resource, sys\nfrom lmls.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit:\n"
    "    pass\nheavy = [m for m in " + repr(HEAVY) + " if m in sys.modules]\n"
    "print(json.dumps([resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, heavy]), file=sys.stderr)\n"
)


def once(args: list[str]) -> tuple[float, float, list[str]]:
    """(wall seconds, peak RSS MiB, heavy modules imported) of one `lmls ARGS --help` in a fresh process."""
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", PROBE, *args, "--help"], capture_output=True, text=True, check=True, timeout=120
    )
    seconds = time.perf_counter() - started
    peak_kib, heavy = json.loads(done.stderr.strip().splitlines()[-1])
    return seconds, peak_kib / 1024.0, heavy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/bench_cli.json"))
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    runs: dict[str, list[tuple[float, float, list[str]]]] = {" ".join(c) or "(overview)": [] for c in COMMANDS}
    for _ in range(args.repeats):
        for command in COMMANDS:
            runs[" ".join(command) or "(overview)"].append(once(command))
    rows = [
        {
            "command": f"lmls {name} --help".replace("lmls (overview)", "lmls"),
            "median_s": statistics.median(r[0] for r in results),
            "max_s": max(r[0] for r in results),
            "peak_rss_mib": statistics.median(r[1] for r in results),
            "heavy_modules": sorted({m for r in results for m in r[2]}),
        }
        for name, results in runs.items()
    ]
    record = {
        "machine": {**describe(), "load_average": os.getloadavg()},
        "repeats": args.repeats,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    for row in rows:
        print(f"{row['command']:40} {row['median_s']:.2f} s (max {row['max_s']:.2f})  heavy: {row['heavy_modules']}")


if __name__ == "__main__":
    main()
