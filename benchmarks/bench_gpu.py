"""Fine-tune-mode training throughput and act() latency at 224 px, on a GPU when there is one.

    python benchmarks/bench_gpu.py --out results/bench_gpu.json                 # cuda if present, else cpu
    python benchmarks/bench_gpu.py --device cpu --steps 2 --act-repeats 3       # a quick CPU run

Training: one LMLS step in fine-tune mode, every weight training (the paper's
setting): B transitions = 3B images (I_t, I_t+1, I_g) augmented on the device
and through the ResNet-18 trunk, the head, F over 4096 per-sample negatives,
backward and Adam. Reported as images/s for fp32, bf16 autocast, channels-last
and torch.compile (each alone). act(): the LMLS controller on one 224 px image
with 4096 candidates, median of repeats. Weights are random: speed does not
depend on them. The JSON names the device (GPU model) it ran on.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch


def training_rate(device: torch.device, batch: int, negatives: int, steps: int, variant: str) -> float:
    from lmls.data.augment import augment
    from lmls.data.config import AugmentConfig
    from lmls.models.encoder import Trunk
    from lmls.models.lmls_model import LMLSModel
    from lmls.training.config import LossConfig
    from lmls.training.losses import lmls_loss

    torch.manual_seed(0)
    model = LMLSModel(Trunk(), 128, 3).to(device).train()
    if variant == "channels_last":
        model.trunk.to(memory_format=torch.channels_last)
    if variant == "compile":
        for module in (model.trunk, model.head, model.dynamics):
            module.compile()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    config = AugmentConfig(input_size=224)
    generator = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 255, (3 * batch, 240, 240, 3), dtype=torch.uint8)
    actions = (torch.randn(batch, 3) * 0.005).to(device)
    negs = (torch.randn(batch, negatives, 3) * 0.005).to(device)

    def step() -> None:
        x = augment(frames, config, generator).to(device, non_blocking=True)
        if variant == "channels_last":
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.autocast(device.type, torch.bfloat16, enabled=variant == "bf16"):
            z = model.head(model.trunk(x))
            z_t, z_next, z_goal = z.float().split(batch)
            loss, _ = lmls_loss(model.dynamics, z_t, actions, z_next, z_goal, LossConfig(), negatives=negs)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    for _ in range(2 if variant != "compile" else 3):  # warm-up (and compilation)
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    started = time.perf_counter()
    for _ in range(steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return steps * 3 * batch / (time.perf_counter() - started)


def act_latency(device: torch.device, candidates: int, repeats: int) -> dict[str, float]:
    from lmls.control.config import PlannerConfig
    from lmls.control.lmls_planner import LMLSController
    from lmls.models.encoder import Trunk
    from lmls.models.lmls_model import LMLSModel

    torch.manual_seed(0)
    model = LMLSModel(Trunk(), 128, 3).to(device).eval()
    info = {"encoding": "translation", "input_size": 224, "image_shape": [224, 224, 3], "median_step_m": 0.007}
    controller = LMLSController(model, torch.randn(candidates, 3) * 0.005, info, PlannerConfig())
    rng = np.random.default_rng(0)
    image, goal = (rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for _ in range(2))
    controller.act(image, goal)
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        started = time.perf_counter()
        controller.act(image, goal)
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - started)
    median = float(np.median(times)) * 1e3
    return {"act_ms": median, "act_hz": 1e3 / median, "candidates": candidates}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="auto", help="cuda, cpu or auto")
    parser.add_argument("--batch", type=int, default=64, help="transitions per step (paper: 64)")
    parser.add_argument("--negatives", type=int, default=4096)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--act-repeats", type=int, default=50)
    parser.add_argument("--variants", nargs="*", default=["fp32", "bf16", "channels_last", "compile"])
    parser.add_argument("--out", type=Path, default=Path("results/bench_gpu.json"))
    args = parser.parse_args()
    name = "cuda" if args.device == "auto" and torch.cuda.is_available() else args.device
    device = torch.device("cpu" if name == "auto" else name)
    named = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    record: dict[str, object] = {
        "device": named,
        "torch": torch.__version__,
        "batch": args.batch,
        "negatives": args.negatives,
        "images_per_step": 3 * args.batch,
        "training_images_per_s": {},
    }
    for variant in args.variants:
        rate = training_rate(device, args.batch, args.negatives, args.steps, variant)
        record["training_images_per_s"][variant] = rate  # type: ignore[index]
        print(f"{named}: fine-tune training at 224 px, {variant}: {rate:.0f} images/s")
    record["act"] = act_latency(device, 4096, args.act_repeats)
    print(f"{named}: act() at 224 px with 4096 candidates: {record['act']['act_ms']:.1f} ms")  # type: ignore[index]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
