"""The trunk's images/s when the frozen-mode feature cache is built: eager against `inference_trunk`.

    python benchmarks/bench_features.py --out results/bench_features.json

A ResNet-18 trunk with the bench's 4 x 4 pooled features, batches of 64
images at 128 px (the bench's input size), one thread, in eval mode under
`torch.inference_mode`: the eager module against the traced, frozen and
optimised one that `lmls.data.trunk_features` and the controllers use on a
CPU. The two alternate within each repeat so that they share the machine's
load; the JSON holds each one's median seconds per batch, images/s, the ratio
and the largest feature difference between them.
"""

from __future__ import annotations

import argparse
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
    parser.add_argument("--out", type=Path, default=Path("results/bench_features.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    eager = Trunk(args.pool_grid).eval()
    trunks = {"eager": eager, "inference_trunk": inference_trunk(eager, args.size, torch.device("cpu"))}
    images = torch.rand(args.batch, 3, args.size, args.size)
    seconds: dict[str, list[float]] = {name: [] for name in trunks}
    features = {}
    with torch.inference_mode():
        for name, trunk in trunks.items():
            features[name] = trunk(images)  # warm-up
        for _ in range(args.repeats):
            for name, trunk in trunks.items():
                start = time.perf_counter()
                trunk(images)
                seconds[name].append(time.perf_counter() - start)
    rows = {}
    for name, times in seconds.items():
        median = float(np.median(times))
        rows[name] = {"seconds_per_batch": median, "images_per_second": args.batch / median}
    ratio = rows["inference_trunk"]["images_per_second"] / rows["eager"]["images_per_second"]
    difference = float((features["inference_trunk"] - features["eager"]).abs().max())
    for name, row in rows.items():
        print(f"{name:16} {row['seconds_per_batch']:.3f} s per batch  {row['images_per_second']:6.1f} images/s")
    print(f"inference_trunk / eager: x{ratio:.2f}; largest feature difference {difference:.1e}")
    record = {
        "benchmark": "features",
        "torch": torch.__version__,
        "machine": describe(),
        "threads": 1,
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
