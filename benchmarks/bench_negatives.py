"""Cost of InfoNCE over M negatives: step time and peak memory against M and batch size.

    python benchmarks/bench_negatives.py --out results/bench_negatives.json
    python benchmarks/bench_negatives.py --device cuda   # on a GPU: peak memory from torch.cuda

One training step of the LMLS loss (forward and backward through F, 128-d
embeddings, 128 hidden units, 3-d actions, Adam) for four ways of scoring the
negatives:
- per-sample: B x M negatives (the paper's sampling), through lmls's loss
  (`lmls.training.info_nce`: fused on the CPU, autograd on a GPU);
- shared: one set of M negatives for the batch (`--shared-negatives`): the action share
  of F's first layer is computed M times instead of B x M;
- autograd: per-sample, through autograd's ops (`info_nce.autograd_only`), every
  B x M x hidden intermediate kept for the backward pass;
- chunked: autograd, scored `--chunk` at a time with activation checkpointing
  (`--chunk`, where autograd runs), so memory is bounded by B x chunk.
Each configuration runs in its own process, so its peak resident memory (CPU) is its own.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

from lmls.machine import describe

MODES = ("per-sample", "shared", "autograd", "chunked")


def measure(mode: str, batch: int, negatives: int, chunk: int, device: str, steps: int) -> dict[str, float]:
    import torch
    import torch.nn.functional as F

    from lmls.models.dynamics import Dynamics
    from lmls.training.config import LossConfig
    from lmls.training.info_nce import autograd_only
    from lmls.training.losses import lmls_loss

    torch.manual_seed(0)
    dynamics = Dynamics(128, 3, 128).to(device)
    optimizer = torch.optim.Adam(dynamics.parameters(), lr=1e-3)
    z = [F.normalize(torch.randn(batch, 128, device=device), dim=-1) for _ in range(3)]
    actions = torch.randn(batch, 3, device=device)
    shape = (negatives, 3) if mode == "shared" else (batch, negatives, 3)
    pool = torch.randn(*shape, device=device)
    config = LossConfig(temperature=0.1, chunk=chunk if mode == "chunked" else None)
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for k in range(steps + 2):
        started = time.perf_counter()
        with autograd_only() if mode in ("autograd", "chunked") else contextlib.nullcontext():
            loss, _ = lmls_loss(dynamics, z[0], actions, z[1], z[2], config, negatives=pool)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if device == "cuda":
            torch.cuda.synchronize()
        if k >= 2:  # two warm-up steps
            times.append(time.perf_counter() - started)
    peak = (
        torch.cuda.max_memory_allocated() / 2**20
        if device == "cuda"
        else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    )
    return {"step_ms": 1e3 * sorted(times)[len(times) // 2], "peak_mib": peak}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--negatives", type=int, nargs="*", default=[256, 1024, 4096, 16384])
    parser.add_argument("--batches", type=int, nargs="*", default=[16, 32, 64, 128], help="at M = 4096")
    parser.add_argument("--batch", type=int, default=64, help="batch size of the M sweep")
    parser.add_argument("--chunk", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=Path("results/bench_negatives.json"))
    parser.add_argument("--one", nargs=3, metavar=("MODE", "BATCH", "M"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        mode, batch, negatives = args.one[0], int(args.one[1]), int(args.one[2])
        print(json.dumps(measure(mode, batch, negatives, args.chunk, args.device, args.steps)))
        return
    rows = []
    sweeps = [(args.batch, m) for m in args.negatives] + [(b, 4096) for b in args.batches if b != args.batch]
    for batch, negatives in sweeps:
        for mode in MODES:
            command = [sys.executable, __file__, "--one", mode, str(batch), str(negatives)]
            command += ["--chunk", str(args.chunk), "--steps", str(args.steps), "--device", args.device]
            done = subprocess.run(command, capture_output=True, text=True, check=True)
            row = {"mode": mode, "batch": batch, "negatives": negatives, **json.loads(done.stdout.splitlines()[-1])}
            rows.append(row)
            print(f"{mode:10s} B={batch:4d} M={negatives:6d}: {row['step_ms']:9.1f} ms, peak {row['peak_mib']:.0f} MiB")
    record = {
        "machine": {**describe(), "device": args.device},
        "chunk": args.chunk,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
