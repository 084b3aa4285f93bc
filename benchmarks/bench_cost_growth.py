"""How collection, the feature cache and training grow with the number of demonstrations and of negatives.

    python benchmarks/bench_cost_growth.py --out results/bench_cost_growth.json

Every stage is the `lmls` command a user runs, each in its own process, timed by wall clock, with the
peak memory of its whole process tree (collection's worker processes included) sampled from /proc every
0.1 s. Memory is split the way the kernel counts it: private memory (RssAnon: what the process allocated)
and file-backed pages (RssFile: the memory-mapped feature cache and the libraries, the kernel's page cache,
given back under memory pressure).

- demonstrations (`--demos`, 50 to 600): `lmls collect` of that many push-correct episodes at the bench's
  128 px and 15 degree camera, then `lmls train` (the cpu preset: frozen trunk, cached 4 x 4 grid features
  of each frame's centre crop and `--views` augmented views) for `--epochs` epochs from an empty cache.
  Training's time splits into the cache and start-up (the wall time less the epochs) and the epochs
  (`train/epoch_seconds` of its metrics).
- negatives (`--negatives`, 256 to 16,384 per sample): `lmls train` for one epoch of the
  `--negatives-demos` dataset at each M, its features already cached.

Work grows linearly when seconds per episode, per cached frame and per (transition x negative) stay flat;
memory is flat when private memory does not grow with the dataset or with M. The JSON names the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

from lmls.machine import describe


def _children() -> dict[int, list[int]]:
    tree: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):  # the process ended meanwhile
                continue
            tree.setdefault(ppid, []).append(int(entry.name))
    return tree


def _tree_memory(root: int) -> tuple[int, int]:
    """(private, file-backed) resident KiB of a process and all its descendants."""
    tree, todo, anon, file = _children(), [root], 0, 0
    while todo:
        pid = todo.pop()
        todo.extend(tree.get(pid, []))
        try:
            fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines())
        except (OSError, ValueError):
            continue
        anon += int(fields.get("RssAnon", "0 kB").split()[0])
        file += int(fields.get("RssFile", "0 kB").split()[0]) + int(fields.get("RssShmem", "0 kB").split()[0])
    return anon, file


def run(command: list[str], log: Path) -> dict[str, float]:
    """Runs a command; its wall time and the peak private and file-backed memory of its process tree."""
    started = time.perf_counter()
    with log.open("w") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT)
        peak = [0, 0]
        done = threading.Event()

        def sample() -> None:
            while not done.wait(0.1):
                anon, file = _tree_memory(process.pid)
                peak[0], peak[1] = max(peak[0], anon), max(peak[1], file)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        code = process.wait()
        done.set()
        sampler.join()
    if code != 0:
        raise SystemExit(f"{' '.join(command)} failed ({code}); see {log}")
    return {"seconds": time.perf_counter() - started, "private_mib": peak[0] / 1024, "file_mib": peak[1] / 1024}


def epochs(run_dir: Path) -> list[float]:
    """Each epoch's seconds, from the run's metrics."""
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [row["train/epoch_seconds"] for row in map(json.loads, lines) if "train/epoch_seconds" in row]


def dataset_size(folder: Path) -> dict[str, int]:
    info = json.loads((folder / "meta" / "info.json").read_text())
    return {"episodes": int(info["total_episodes"]), "frames": int(info["total_frames"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="push-correct", help="the lmls task collected")
    parser.add_argument("--demos", type=int, nargs="+", default=[50, 100, 200, 400, 600])
    parser.add_argument("--negatives", type=int, nargs="+", default=[256, 1024, 4096, 16384], help="M per sample")
    parser.add_argument("--negatives-demos", type=int, default=100, help="the dataset (one of --demos) of the M sweep")
    parser.add_argument("--epochs", type=int, default=2, help="training epochs in the demonstrations sweep")
    parser.add_argument("--image-size", type=int, default=128, help="camera pixels (the bench's 128)")
    parser.add_argument("--views", type=int, default=4, help="augmented views cached per frame (the cpu preset's 4)")
    parser.add_argument("--workers", type=int, default=2, help="collection processes")
    parser.add_argument("--work", type=Path, default=Path("runs/cost-growth"), help="datasets, caches and runs")
    parser.add_argument("--out", type=Path, default=Path("results/bench_cost_growth.json"))
    args = parser.parse_args()
    if args.negatives_demos not in args.demos:
        parser.error(f"--negatives-demos {args.negatives_demos} must be one of --demos {args.demos}")
    lmls = [sys.executable, "-m", "lmls"]
    train = ["train", "--weights", "random", "--pool-grid", "4", "--stride", "2", "--temperature", "0.1"]
    train += ["--views", str(args.views)]
    shutil.rmtree(args.work, ignore_errors=True)
    args.work.mkdir(parents=True)
    os.environ.setdefault("MUJOCO_GL", "egl")
    record: dict[str, object] = {"machine": describe(), "settings": {k: str(v) for k, v in vars(args).items()}}
    demos_rows, negatives_rows = [], []
    for count in args.demos:
        data = args.work / f"data-{count}"
        episodes = ["--task", args.task, "--episodes", str(count), "--workers", str(args.workers)]
        camera = ["--image-size", str(args.image_size), "--tilt", "15"]
        collect = run([*lmls, "collect", *episodes, *camera, "--out", str(data)], args.work / f"collect-{count}.log")
        size = dataset_size(data)
        run_dir = args.work / f"train-{count}"
        cache = ["--cache-dir", str(args.work / f"cache-{count}")]
        trained = run(
            [*lmls, *train, str(data), "--epochs", str(args.epochs), *cache, "--out", str(run_dir)],
            args.work / f"train-{count}.log",
        )
        seconds = epochs(run_dir)
        row = {
            **size,
            "collect": collect | {"seconds_per_episode": collect["seconds"] / size["episodes"]},
            "train": trained
            | {
                "epoch_seconds": seconds,
                "cache_and_startup_seconds": trained["seconds"] - sum(seconds),
                "epoch_seconds_per_frame": min(seconds) / size["frames"],
            },
        }
        demos_rows.append(row)
        print(
            f"{count:4d} demos, {size['frames']:6d} frames: collect {collect['seconds']:6.1f} s "
            f"({collect['private_mib']:5.0f} MiB private); train {trained['seconds']:6.1f} s, of which epochs "
            f"{', '.join(f'{s:.1f}' for s in seconds)} s ({trained['private_mib']:5.0f} MiB private, "
            f"{trained['file_mib']:5.0f} MiB file-backed)"
        )
    data = args.work / f"data-{args.negatives_demos}"
    cache = ["--cache-dir", str(args.work / f"cache-{args.negatives_demos}")]
    for m in args.negatives:
        run_dir = args.work / f"negatives-{m}"
        trained = run(
            [*lmls, *train, str(data), "--epochs", "1", "--negatives", str(m), *cache, "--out", str(run_dir)],
            args.work / f"negatives-{m}.log",
        )
        seconds = epochs(run_dir)[0]
        negatives_rows.append({"negatives": m, **trained, "epoch_seconds": seconds})
        print(f"M = {m:6d}: epoch {seconds:7.1f} s, {trained['private_mib']:5.0f} MiB private")
    record |= {"demos": demos_rows, "negatives": negatives_rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
