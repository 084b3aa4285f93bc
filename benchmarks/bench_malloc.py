"""glibc's malloc thresholds on a CPU training step: its defaults against `lmls.malloc.keep_large_buffers`.

    python benchmarks/bench_malloc.py --out results/bench_malloc.json

One training step (forward, backward, fused Adam) of BC (the 2F x 512-256-128-3 MLP) and IBC (the 2F x 128 image
head, 1024 shared counter-examples) on the bench's features (F = 8192: the 4 x 4 pooled trunk, frozen), batch 64,
one thread. Each measurement is a fresh process, since the thresholds hold for a whole process: `system` keeps
glibc's defaults (`LMLS_MALLOC=system`), `keep` raises them as the `lmls` command does. The two alternate within each
repeat so that they share the machine's load. The JSON holds, per method and setting, the median over repeats of the
milliseconds per step (wall, user, kernel), the minor page faults per step, the peak RSS, and whether the weights
after the timed steps are bit-for-bit the same in both settings.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

from bench_optimizer import build, step_arguments, write_record  # a sibling script: python puts its folder on the path

SETTINGS = ("system", "keep")


def child(method: str, setting: str, steps: int, batch: int, feature_dim: int) -> dict[str, float | str]:
    """Runs in its own process: times `steps` training steps after 5 warm-up steps."""
    import hashlib
    import resource
    import time

    import torch

    from lmls.malloc import keep_large_buffers
    from lmls.training.policy_trainer import bc_loss, ibc_loss

    if setting == "keep" and not keep_large_buffers():
        raise SystemExit("keep_large_buffers did nothing: not glibc, or MALLOC_* / LMLS_MALLOC set")
    torch.set_num_threads(1)
    model = build(method, feature_dim)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3, fused=True)
    loss_of = {"bc": bc_loss, "ibc": ibc_loss}[method]
    generator = torch.Generator().manual_seed(1)

    def step() -> None:
        f_t, f_g = torch.randn(2, batch, feature_dim, generator=generator)
        actions = torch.randn(batch, 3, generator=generator)
        negatives = torch.randn(1024, 3, generator=generator) if method == "ibc" else None
        loss, _ = loss_of(model, f_t, f_g, actions, negatives)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    for _ in range(5):
        step()
    before, start = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(steps):
        step()
    wall, after = time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF)
    weights = b"".join(p.detach().numpy().tobytes() for p in model.parameters() if p.requires_grad)
    return {
        "ms_per_step": wall / steps * 1e3,
        "user_ms_per_step": (after.ru_utime - before.ru_utime) / steps * 1e3,
        "kernel_ms_per_step": (after.ru_stime - before.ru_stime) / steps * 1e3,
        "minor_faults_per_step": (after.ru_minflt - before.ru_minflt) / steps,
        "peak_rss_mb": after.ru_maxrss / 1024,
        "weights_sha1": hashlib.sha1(weights).hexdigest(),
    }


def measure(method: str, setting: str, args: argparse.Namespace) -> dict[str, float | str]:
    from lmls.malloc import OPT_OUT

    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != OPT_OUT}
    command = [sys.executable, __file__, "--child", method, setting, "--steps", str(args.steps)]
    command += ["--batch", str(args.batch), "--feature-dim", str(args.feature_dim)]
    done = subprocess.run(command, env=env, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = step_arguments(__doc__.splitlines()[0], 100, Path("results/bench_malloc.json"))
    parser.add_argument("--child", nargs=2, metavar=("METHOD", "SETTING"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(*args.child, args.steps, args.batch, args.feature_dim)))
        return
    results: dict[str, dict] = {}
    for method in ("bc", "ibc"):
        runs: dict[str, list[dict]] = {setting: [] for setting in SETTINGS}
        for _ in range(args.repeats):
            for setting in SETTINGS:
                runs[setting].append(measure(method, setting, args))
        rows: dict[str, dict] = {}
        for setting, timings in runs.items():
            rows[setting] = {
                key: sorted(t[key] for t in timings)[len(timings) // 2] for key in timings[0] if key != "weights_sha1"
            }
        rows["keep"]["speedup"] = rows["system"]["ms_per_step"] / rows["keep"]["ms_per_step"]
        digests = {t["weights_sha1"] for timings in runs.values() for t in timings}
        results[method] = {**rows, "same_weights": len(digests) == 1}
        for setting, row in rows.items():
            print(
                f"{method:4} {setting:6} {row['ms_per_step']:6.1f} ms/step  user {row['user_ms_per_step']:5.1f}  "
                f"kernel {row['kernel_ms_per_step']:5.1f}  faults/step {row['minor_faults_per_step']:7.0f}  "
                f"peak RSS {row['peak_rss_mb']:6.0f} MB" + (f"  x{row['speedup']:.2f}" if "speedup" in row else "")
            )
        print(f"{method:4} same weights in both settings: {results[method]['same_weights']}")
    write_record(args, "malloc", results, libc=" ".join(platform.libc_ver()))


if __name__ == "__main__":
    main()
