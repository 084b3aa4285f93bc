"""Adam's step on a CPU: torch's per-tensor loop against its fused kernel, on the baselines' networks.

    python benchmarks/bench_optimizer.py --out results/bench_optimizer.json

One training step (forward, backward, optimiser) of BC (the 2F x 512-256-128-3
MLP) and IBC (the 2F x 128 image head, 1024 shared counter-examples) on the
bench's features (F = 8192: the 4 x 4 pooled trunk, frozen), batch 64, one
thread, with `torch.optim.Adam` in each of its three implementations: the
per-tensor loop (`foreach=False`, torch's CPU default), `foreach=True`, and
`fused=True` (what `lmls.training.optim.adam` builds). The implementations
alternate within each repeat so that they share the machine's load; the JSON
holds the median milliseconds of each part and, after the timed steps from
the same start, the largest weight difference from the per-tensor loop.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from lmls.machine import describe

KINDS = {"per-tensor": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}


def build(method: str, feature_dim: int):
    import torch

    from lmls.models.baselines import BCPolicy, IBCEnergy
    from lmls.models.encoder import Trunk

    torch.manual_seed(0)
    trunk = Trunk()
    trunk.feature_dim = feature_dim  # only the heads train on cached features; the trunk is never run
    model = BCPolicy(trunk, 3) if method == "bc" else IBCEnergy(trunk, 3)
    model.trunk.requires_grad_(False)
    return model


def measure(method: str, kind: str, steps: int, batch: int, feature_dim: int) -> tuple[dict[str, float], object]:
    import numpy as np
    import torch

    from lmls.training.policy_trainer import bc_loss, ibc_loss

    model = build(method, feature_dim)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3, **KINDS[kind])
    loss_of = {"bc": bc_loss, "ibc": ibc_loss}[method]
    generator = torch.Generator().manual_seed(1)
    parts: dict[str, list[float]] = {"forward": [], "backward": [], "step": []}
    for _ in range(steps):
        f_t, f_g = torch.randn(2, batch, feature_dim, generator=generator)
        actions = torch.randn(batch, 3, generator=generator)
        negatives = torch.randn(1024, 3, generator=generator) if method == "ibc" else None
        start = time.perf_counter()
        loss, _ = loss_of(model, f_t, f_g, actions, negatives)
        forward = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        backward = time.perf_counter()
        optimizer.step()
        done = time.perf_counter()
        for name, seconds in (
            ("forward", forward - start),
            ("backward", backward - forward),
            ("step", done - backward),
        ):
            parts[name].append(seconds * 1e3)
    median = {name: float(np.median(values[2:])) for name, values in parts.items()}  # the first two warm up
    return median, [p.detach().clone() for p in model.parameters() if p.requires_grad]


def step_arguments(description: str, steps: int, out: Path) -> argparse.ArgumentParser:
    """The options of a benchmark of one training step on the bench's features (this one, bench_malloc)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--feature-dim", type=int, default=8192)
    parser.add_argument("--out", type=Path, default=out)
    return parser


def write_record(args: argparse.Namespace, benchmark: str, results: dict, **facts: object) -> None:
    """Writes a one-thread step benchmark's JSON to `args.out`: its settings, `facts` and `results`."""
    record = {
        "benchmark": benchmark,
        **facts,
        "machine": describe(),
        "threads": 1,
        "steps": args.steps,
        "repeats": args.repeats,
        "batch": args.batch,
        "feature_dim": args.feature_dim,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.out}")


def main() -> None:
    import torch

    args = step_arguments(__doc__.splitlines()[0], 30, Path("results/bench_optimizer.json")).parse_args()
    torch.set_num_threads(1)
    results: dict[str, dict] = {}
    for method in ("bc", "ibc"):
        runs: dict[str, list[dict[str, float]]] = {kind: [] for kind in KINDS}
        weights = {}
        for _ in range(args.repeats):
            for kind in KINDS:
                timing, weights[kind] = measure(method, kind, args.steps, args.batch, args.feature_dim)
                runs[kind].append(timing)
        rows = {}
        for kind, timings in runs.items():
            row = {part: sorted(t[part] for t in timings)[len(timings) // 2] for part in timings[0]}
            row["total"] = sum(row.values())
            row["max_weight_difference"] = max(
                float((a - b).abs().max()) for a, b in zip(weights[kind], weights["per-tensor"], strict=True)
            )
            rows[kind] = row
        for row in rows.values():
            row["speedup_total"] = rows["per-tensor"]["total"] / row["total"]
            row["speedup_step"] = rows["per-tensor"]["step"] / row["step"]
        results[method] = rows
        for kind, row in rows.items():
            print(
                f"{method:4} {kind:10} forward {row['forward']:6.1f} ms  backward {row['backward']:6.1f} ms  "
                f"step {row['step']:6.1f} ms  total x{row['speedup_total']:.2f}  step x{row['speedup_step']:.2f}  "
                f"max |dw| {row['max_weight_difference']:.1e}"
            )
    write_record(args, "optimizer", results, torch=torch.__version__)


if __name__ == "__main__":
    main()
