"""The trunk's images/s when the frozen-mode feature cache is built: eager, `inference_trunk` and torch.compile.

    python benchmarks/bench_features.py --out results/bench_features.json

A ResNet-18 trunk with the bench's 4 x 4 pooled features, batches of 64
images at 128 px (the bench's input size), one thread, in eval mode under
`torch.inference_mode`: the eager module against the traced, frozen and
optimised one that `lmls.data.trunk_features` and the controllers use on a
CPU, and the eager module under torch.compile (inductor; its compilation is
timed apart). They alternate within each repeat so that they share the
machine's load; the JSON holds each one's median seconds per batch, images/s,
its ratio to eager and its largest feature difference from eager.
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path

from lmls.machine import describe


def main() -> None:
    import numpy as np
    import torch

    from lmls.models.encoder import Trunk, inference_trunk

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--pool-grid", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", type=Path, default=Path("results/bench_features.json"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    eager = Trunk(args.pool_grid).eval()
    trunks = {
        "eager": eager,
        "inference_trunk": inference_trunk(eager, args.size, torch.device("cpu")),
        "compile": torch.compile(copy.deepcopy(eager)),
    }
    images = torch.rand(args.batch, 3, args.size, args.size)
    seconds: dict[str, list[float]] = {name: [] for name in trunks}
    features, warm_up = {}, {}
    with torch.inference_mode():
        for name, trunk in trunks.items():
            start = time.perf_counter()
            features[name] = trunk(images)  # warm-up (compile: its compilation)
            warm_up[name] = time.perf_counter() - start
        for _ in range(args.repeats):
            for name, trunk in trunks.items():
                start = time.perf_counter()
                trunk(images)
                seconds[name].append(time.perf_counter() - start)
    rows = {}
    for name, times in seconds.items():
        median = float(np.median(times))
        rows[name] = {
            "seconds_per_batch": median,
            "images_per_second": args.batch / median,
            "first_call_seconds": warm_up[name],
            "over_eager": float(np.median(seconds["eager"])) / median,
            "max_feature_difference": float((features[name] - features["eager"]).abs().max()),
        }
    ratio = rows["inference_trunk"]["over_eager"]
    difference = rows["inference_trunk"]["max_feature_difference"]
    for name, row in rows.items():
        print(
            f"{name:16} {row['seconds_per_batch']:.3f} s per batch  {row['images_per_second']:6.1f} images/s  "
            f"x{row['over_eager']:.2f} eager  first call {row['first_call_seconds']:.1f} s  "
            f"largest feature difference {row['max_feature_difference']:.1e}"
        )
    record = {
        "benchmark": "features",
        "torch": torch.__version__,
        "machine": describe(),
        "threads": args.threads,
        "size": args.size,
        "batch": args.batch,
        "pool_grid": args.pool_grid,
        "repeats": args.repeats,
        "results": rows,
        "speedup": ratio,
        "max_feature_difference": difference,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
