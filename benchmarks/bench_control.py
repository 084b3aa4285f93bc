"""Planner latency and frozen-mode training throughput, measured side by side.

    python benchmarks/bench_control.py --out results/bench_control.json

act(): one 224 px wrist image through the LMLS controller with 4096 candidates,
split into encoder (resize + trunk + head), dynamics + scoring, and the rest, and
set against one plain fp32 torchvision ResNet-18 forward pass timed in the same
process. Encoders: the trunk by each of lmls's CPU paths (`--encoder`: traced,
eager, channels-last, compile, bf16, int8), with its features' error against
eager fp32.
Training: samples/s of lmls's frozen-mode step (cached trunk features, F's
first layer factorised) against a straightforward reference step at the same
batch size and negatives (trunk run on the images every step, F applied to the
concatenated [i; a] of every sample-negative pair). Weights are random: speed
does not depend on them.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from lmls.control.config import PlannerConfig
from lmls.control.lmls_planner import LMLSController
from lmls.data.augment import augment
from lmls.data.config import AugmentConfig
from lmls.machine import describe
from lmls.models.encoder import Trunk
from lmls.models.lmls_model import LMLSModel
from lmls.training.config import LossConfig
from lmls.training.losses import lmls_loss


def model_info(size: int) -> dict[str, object]:
    return {"encoding": "translation", "input_size": size, "image_shape": [size, size, 3], "median_step_m": 0.007}


def bench_act(size: int, candidates: int, repeats: int) -> dict[str, float]:
    torch.manual_seed(0)
    model = LMLSModel(Trunk(), 128, 3).eval()
    controller = LMLSController(model, torch.randn(candidates, 3) * 0.005, model_info(size), PlannerConfig())
    rng = np.random.default_rng(0)
    image, goal = (rng.integers(0, 255, (size, size, 3), dtype=np.uint8) for _ in range(2))
    controller.act(image, goal)  # warm-up; the goal embedding is cached from here on
    encoder, scoring, total = [], [], []
    for _ in range(repeats):
        start = time.perf_counter()
        controller.act(image, goal)
        total.append(time.perf_counter() - start)
        start = time.perf_counter()
        embedding, _ = controller.encode(image)
        encoder.append(time.perf_counter() - start)
        start = time.perf_counter()
        int(torch.argmin(controller.scores(embedding, controller.goal_embedding(goal))))
        scoring.append(time.perf_counter() - start)
    enc, sco, tot = (float(np.median(x)) * 1000 for x in (encoder, scoring, total))
    return {
        "act_ms": tot,
        "act_hz": 1000 / tot,
        "encoder_ms": enc,
        "dynamics_scoring_ms": sco,
        "other_ms": max(tot - enc - sco, 0.0),
        "scoring_share_of_encoder": sco / enc,
        "candidates": candidates,
    }


def reference_step(
    model: LMLSModel,
    images: torch.Tensor,
    actions: torch.Tensor,
    negatives: torch.Tensor,
    optimizer: torch.optim.Optimizer,
    augment_config: AugmentConfig,
    generator: torch.Generator,
) -> None:
    """A plain implementation: encode every image every step, run F on each concatenated pair."""
    batch = len(actions)
    with torch.no_grad():
        features = model.trunk(augment(images, augment_config, generator))
    z = model.head(features)
    z_t, z_next, z_goal = z.split(batch)
    weight = torch.cat([model.dynamics.embed_in.weight, model.dynamics.action_in.weight], dim=1)
    bias = model.dynamics.embed_in.bias
    candidates = torch.cat([actions[:, None], negatives], dim=1)  # (B, 1+M, A)
    pairs = torch.cat([z_t[:, None].expand(-1, candidates.shape[1], -1), candidates], dim=-1)
    predicted = F.normalize(model.dynamics.rest(F.linear(pairs, weight, bias)), dim=-1)
    logits = (predicted * z_goal[:, None]).sum(-1)
    loss = F.cross_entropy(logits, torch.zeros(batch, dtype=torch.long)) + F.mse_loss(predicted[:, 0], z_next)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()


def bench_training(size: int, batch: int, negatives: int, steps: int) -> dict[str, float]:
    torch.manual_seed(0)
    model = LMLSModel(Trunk(), 128, 3)
    model.trunk.requires_grad_(False).eval()
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    generator = torch.Generator().manual_seed(0)
    augment_config = AugmentConfig(input_size=size)
    bank = torch.randn(2048, 512).abs()  # stands in for the memory-mapped feature cache
    frames = torch.randint(0, 255, (3 * batch, round(size * 240 / 224), round(size * 240 / 224), 3), dtype=torch.uint8)
    actions, negs = torch.randn(batch, 3) * 0.005, torch.randn(batch, negatives, 3) * 0.005

    def lmls_step() -> None:
        rows = torch.randint(0, len(bank), (3 * batch,), generator=generator)
        z = model.head(bank[rows])
        z_t, z_next, z_goal = z.split(batch)
        loss, _ = lmls_loss(model.dynamics, z_t, actions, z_next, z_goal, LossConfig(), negatives=negs)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    def timed(fn, count: int) -> float:
        fn()
        start = time.perf_counter()
        for _ in range(count):
            fn()
        return count * batch / (time.perf_counter() - start)

    lmls_rate = timed(lmls_step, steps)
    reference_rate = timed(
        lambda: reference_step(model, frames, actions, negs, optimizer, augment_config, generator), max(2, steps // 10)
    )
    return {
        "frozen_samples_per_s": lmls_rate,
        "reference_samples_per_s": reference_rate,
        "speedup": lmls_rate / reference_rate,
        "batch": batch,
        "negatives": negatives,
        "input_size": size,
    }


def _median_ms(fn, repeats: int) -> tuple[float, torch.Tensor]:
    """fn()'s median milliseconds over `repeats` calls after 3 warm-up calls, and its last output."""
    with torch.inference_mode():
        for _ in range(3):
            fn()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            out = fn()
            times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1000, out


def bench_encoder_paths(size: int, repeats: int) -> dict[str, object]:
    """One image through ResNet-18 by each of lmls's CPU paths (`lmls eval --encoder`), in this process, beside a
    plain torchvision ResNet-18: the reference act() is compared against. Each path's features are compared with
    the eager fp32 trunk's (int8's calibrated on random images here: its error says little; its latency does
    not depend on them)."""
    from torchvision.models import resnet18

    from lmls.machine import cpuinfo
    from lmls.models.config import ENCODER_PATHS
    from lmls.models.encoder import available_path, encoder_path

    torch.manual_seed(0)
    x = torch.rand(1, 3, size, size)
    plain = resnet18(weights=None).eval()
    trunk = Trunk().eval()
    calibration = torch.rand(8, 3, size, size)
    flags = cpuinfo()[1]
    rows: dict[str, dict[str, float]] = {
        "plain torchvision resnet18, fp32": {"ms": _median_ms(lambda: plain(x), repeats)[0]}
    }
    with torch.inference_mode():
        reference = trunk(x)
    for path in ENCODER_PATHS:
        with torch.no_grad():
            net = encoder_path(trunk, size, torch.device("cpu"), path, calibration)
        ms, got = _median_ms(lambda net=net: net(x), repeats)
        name = f"trunk {path}" + (" (lmls's default)" if path == "traced" else "")
        error = float((got - reference).abs().max() / reference.abs().max())
        rows[name] = {"ms": ms, "max_relative_error": error, "runs_as": available_path(path, torch.device("cpu"))}
    return {"bf16_hardware": "avx512_bf16" in flags or "amx_bf16" in flags, "paths": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=224, help="input pixels")
    parser.add_argument("--candidates", type=int, default=4096, help="planner candidates")
    parser.add_argument("--negatives", type=int, default=1024, help="InfoNCE negatives per sample")
    parser.add_argument("--repeats", type=int, default=30, help="act() calls timed")
    parser.add_argument("--steps", type=int, default=20, help="training steps timed (reference: a tenth)")
    parser.add_argument("--out", type=Path, default=Path("results/bench_control.json"), help="JSON output")
    args = parser.parse_args()
    torch.set_num_threads(os.cpu_count() or 1)
    results = {"machine": {**describe(), "device": "cpu"}}
    results["act"] = bench_act(args.size, args.candidates, args.repeats)
    results["encoders"] = bench_encoder_paths(args.size, args.repeats)
    plain = results["encoders"]["paths"]["plain torchvision resnet18, fp32"]["ms"]
    results["act"]["plain_resnet18_ms"] = plain
    results["act"]["act_over_plain_resnet18"] = results["act"]["act_ms"] / plain
    results["training"] = bench_training(args.size, 64, args.negatives, args.steps)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
