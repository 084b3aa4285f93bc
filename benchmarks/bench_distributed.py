"""Training throughput with 1 and 2 data-parallel processes (gloo) on this CPU, side by side.

    python benchmarks/bench_distributed.py --out results/bench_distributed.json

A synthetic dataset (random-texture frames, a random-walk camera) is trained
with `lmls train` in frozen mode (cached trunk features: the CPU default; the
step is small, so communication shows) and in fine-tune mode at 64 px (the
trunk trains; compute dominates), once with one process and once with
`--processes 2`, at the same global batch. Reported: samples/s of the training
epochs (feature caching excluded) and the peak resident memory of the
processes. On two cores, two processes share the same two cores that one
process's intra-op threads use, so no speed-up is expected here; the benchmark
shows the overhead and that the path works. Each process gets cores / processes threads.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from lmls.machine import describe


def synthetic_dataset(root: Path, episodes: int, length: int, size: int) -> Path:
    from lmls import geometry
    from lmls.data.episode import Episode
    from lmls.data.writer import DatasetWriter

    rng = np.random.default_rng(0)
    with DatasetWriter(root, fps=10) as writer:
        for k in range(episodes):
            steps = [
                geometry.from_rotation_vector(rng.normal(0, 0.02, 3), rng.normal(0, 0.01, 3)) for _ in range(length)
            ]
            poses = np.stack(_walk(steps))
            images = rng.integers(0, 255, (length, size, size, 3), dtype=np.uint8)
            labels = (np.arange(length) >= length // 2).astype(np.int64)
            writer.add_episode(Episode({"wrist": images}, poses, f"synthetic {k}", gripper_labels=labels))
    return root


def _walk(steps: list[np.ndarray]) -> list[np.ndarray]:
    from lmls import geometry

    poses = [steps[0]]
    for step in steps[1:]:
        poses.append(geometry.compose(poses[-1], step))
    return poses


def run(dataset: Path, work: Path, processes: int, mode: list[str], epochs: int) -> dict[str, float]:
    out = work / f"run-{processes}-{mode[1]}"
    command = [sys.executable, "-m", "lmls", "train", str(dataset), "--out", str(out), "--epochs", str(epochs)]
    command += ["--preset", "paper", "--batch-size", "64", "--negatives", "256", "--temperature", "0.1"]
    command += ["--no-progress", *mode]
    command += ["--processes", str(processes)] if processes > 1 else []
    threads = max(1, (os.cpu_count() or 1) // processes)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), LMLS_CACHE_DIR=str(work / "cache"))
    # A fresh wrapper process per run, so the peak it reports is this run's (its largest descendant's).
    wrapper = (
        "import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, capture_output=True); "
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)"
    )
    wrapped = [sys.executable, "-c", wrapper, *command]
    done = subprocess.run(wrapped, env=env, check=True, capture_output=True, text=True)
    peak = int(done.stdout.split()[-1])
    lines = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line]
    seconds = sum(m["train/epoch_seconds"] for m in lines[1:])  # the first epoch warms up
    from lmls.models.checkpoint import last_checkpoint

    saved = json.loads((last_checkpoint(out) / "config.json").read_text())
    per_epoch = saved["samples_seen"] / len(lines)
    return {
        "processes": processes,
        "samples_per_s": per_epoch * (len(lines) - 1) / seconds,
        "epoch_seconds": seconds / (len(lines) - 1),
        "peak_rss_mib_largest_process": peak / 1024,
        "final_train_loss": lines[-1]["train/loss"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--length", type=int, default=40)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--out", type=Path, default=Path("results/bench_distributed.json"))
    args = parser.parse_args()
    modes = {
        "frozen": ["--mode", "frozen", "--input-size", "64", "--views", "2"],
        "finetune-64px": ["--mode", "finetune", "--input-size", "64"],
    }
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        dataset = synthetic_dataset(work / "ds", args.episodes, args.length, 72)
        for name, mode in modes.items():
            for processes in (1, 2):
                row = {"mode": name, **run(dataset, work, processes, mode, args.epochs)}
                rows.append(row)
                print(f"{name:14s} {processes} process(es): {row['samples_per_s']:8.1f} samples/s")
    record = {"machine": describe(), "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
