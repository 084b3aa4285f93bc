"""Achieved GFLOPS of LMLS's training steps as a fraction of the machine's measured matmul peak.

    python benchmarks/bench_training_flops.py --out results/bench_training_flops.json

In one process, at torch's thread count (`--threads`, default all cores):

- matmul peak: the best of fp32 `torch.mm` on square matrices (`--peak-sizes`), 2 n^3 FLOP each;
- the frozen step (`lmls train`'s CPU default): cached trunk features (the bench's 4 x 4
  grid, 8,192 per frame) through the projection head for i_t, i_{t+1} and i_g, F on the
  positive and on M negatives per sample, InfoNCE + dynamics MSE, G's BCE on a batch of
  frames, backward, fused Adam: the same functions `lmls.training.trainer` calls;
- the same frozen step with InfoNCE through plain autograd (`autograd` rows), the reference that
  `lmls.training.info_nce` replaces;
- the fine-tune step (`--mode finetune`, the paper's): the same with the ResNet-18 trunk run
  and trained on the images every step.

A step's FLOP are counted by `torch.utils.flop_counter.FlopCounterMode` (matmuls and
convolutions, forward and backward; element-wise work is not counted) on the autograd path,
so both paths of a step are credited the same work, and its time is the
median of `--steps` steps after warm-up. The kinds alternate within each repeat so that they
share the machine's load. The JSON names the machine (CPU model and flags, threads).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from lmls.machine import describe
from lmls.training.info_nce import autograd_only


def matmul_gflops(size: int, repeats: int) -> float:
    import torch

    a, b = torch.randn(size, size), torch.randn(size, size)
    out = torch.empty(size, size)
    torch.mm(a, b, out=out)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        torch.mm(a, b, out=out)
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 / best / 1e9


class Step:
    """One LMLS training step on random data of the bench's shapes, with its FLOP counted once."""

    def __init__(self, mode: str, batch: int, negatives: int, size: int, pool_grid: int, fused: bool = True) -> None:
        import torch

        from lmls.models.encoder import Trunk
        from lmls.models.lmls_model import LMLSModel
        from lmls.training.config import LossConfig
        from lmls.training.optim import adam

        torch.manual_seed(0)
        self.mode, self.batch, self.negatives, self.size, self.fused = mode, batch, negatives, size, fused
        trunk = Trunk(pool_grid)
        self.model = LMLSModel(trunk, 128, 3)
        if mode == "frozen":
            self.model.trunk.requires_grad_(False)
        self.model.train(mode == "finetune")
        self.optimizer = adam([p for p in self.model.parameters() if p.requires_grad], lr=1e-4)
        self.loss = LossConfig(temperature=0.1)
        generator = torch.Generator().manual_seed(1)
        rows = 3 * batch
        if mode == "frozen":
            self.inputs = torch.randn(rows, trunk.feature_dim, generator=generator)
            self.gripper_inputs = torch.randn(batch, trunk.feature_dim, generator=generator)
        else:
            self.inputs = torch.rand(rows, 3, size, size, generator=generator)
            self.gripper_inputs = torch.rand(batch, 3, size, size, generator=generator)
        self.actions = torch.randn(batch, 3, generator=generator)
        self.negative_actions = torch.randn(batch, negatives, 3, generator=generator)
        self.labels = (torch.rand(batch, generator=generator) > 0.5).float()
        self.flop = self._count()

    def _features(self, inputs):
        return inputs if self.mode == "frozen" else self.model.trunk(inputs)

    def __call__(self) -> None:
        if self.fused:
            self._step()
        else:
            with autograd_only():
                self._step()

    def _step(self) -> None:
        import torch.nn.functional as F

        from lmls.training.losses import lmls_loss

        z = self.model.head(self._features(self.inputs))
        z_t, z_next, z_goal = z.split(self.batch)
        loss, _ = lmls_loss(
            self.model.dynamics, z_t, self.actions, z_next, z_goal, self.loss, negatives=self.negative_actions
        )
        logits = self.model.gripper_logits(self._features(self.gripper_inputs))
        loss = loss + F.binary_cross_entropy_with_logits(logits, self.labels)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()

    def _count(self) -> int:
        """The FLOP of the step's mathematics: counted on the autograd path, whose every product is a counted op."""
        from torch.utils.flop_counter import FlopCounterMode

        counter = FlopCounterMode(display=False)
        with counter, autograd_only():
            self._step()
        return int(counter.get_total_flops())


def main() -> None:
    import torch

    from lmls.malloc import keep_large_buffers

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's, all cores)")
    parser.add_argument("--batch", type=int, default=64, help="transitions per step (the bench's 64)")
    parser.add_argument("--negatives", type=int, nargs="+", default=[256, 1024, 4096], help="M per sample")
    parser.add_argument("--finetune-batch", type=int, default=8, help="transitions per fine-tune step")
    parser.add_argument("--size", type=int, default=128, help="fine-tune image side, px (the bench's 128)")
    parser.add_argument("--pool-grid", type=int, default=4)
    parser.add_argument("--steps", type=int, default=20, help="timed steps per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--peak-sizes", type=int, nargs="+", default=[1024, 2048, 4096])
    parser.add_argument("--no-finetune", action="store_true", help="leave out the fine-tune step")
    parser.add_argument("--out", type=Path, default=Path("results/bench_training_flops.json"))
    args = parser.parse_args()
    keep_large_buffers()  # what the lmls command does first (lmls.malloc)
    if args.threads:
        torch.set_num_threads(args.threads)
    steps = {}
    for m in args.negatives:
        steps[f"frozen M={m}"] = Step("frozen", args.batch, m, args.size, args.pool_grid)
        steps[f"frozen M={m} autograd"] = Step("frozen", args.batch, m, args.size, args.pool_grid, fused=False)
    if not args.no_finetune:
        steps[f"finetune {args.size}px"] = Step("finetune", args.finetune_batch, 256, args.size, args.pool_grid)
    peaks: dict[int, list[float]] = {n: [] for n in args.peak_sizes}
    seconds: dict[str, list[float]] = {name: [] for name in steps}
    for step in steps.values():
        step()  # warm-up
    for _ in range(args.repeats):
        for n in args.peak_sizes:
            peaks[n].append(matmul_gflops(n, 5))
        for name, step in steps.items():
            count = max(2, args.steps // 4) if name.startswith("finetune") else args.steps
            for _ in range(count):
                start = time.perf_counter()
                step()
                seconds[name].append(time.perf_counter() - start)
    peak = max(max(v) for v in peaks.values())
    rows = {}
    print(f"fp32 matmul peak: {peak:.1f} GFLOPS ({torch.get_num_threads()} threads)")
    for name, step in steps.items():
        median = statistics.median(seconds[name])
        gflops = step.flop / median / 1e9
        rows[name] = {
            "batch": step.batch,
            "negatives": step.negatives,
            "gflop_per_step": step.flop / 1e9,
            "median_ms": median * 1e3,
            "gflops": gflops,
            "fraction_of_peak": gflops / peak,
            "samples_per_second": step.batch / median,
            "info_nce": "lmls.training.info_nce" if step.fused else "autograd",
        }
        print(
            f"{name:18} {step.flop / 1e9:7.2f} GFLOP  {median * 1e3:8.1f} ms  {gflops:6.1f} GFLOPS  "
            f"{gflops / peak:5.1%} of peak  {step.batch / median:7.1f} samples/s"
        )
    record = {
        "benchmark": "training_flops",
        "machine": describe(),
        "matmul_gflops": {str(n): max(v) for n, v in peaks.items()},
        "peak_gflops": peak,
        "steps": rows,
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
