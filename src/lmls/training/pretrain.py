"""`lmls pretrain`: an R3M-style time-contrastive representation, made here.

Pre-trained weights cannot be downloaded on every machine, and the method works
only as well as its representation (the paper: R3M 90% vs ImageNet 40% on push).
This trains a ResNet-18 trunk end to end with R3M's time-contrastive objective
(Nair et al. 2022, without the language term) on episodes of *other* tasks:

    anchor I_t, positive I_{t+d} (1 <= d <= window), hard negative I_{t+D} (D >= 3 window)
    from the same episode; the other samples' positives in the batch are negatives too
    sim(a, b) = -||a - b||_2 (R3M's choice), loss = InfoNCE over [pos, hard neg, batch negs]
    + l1 and l2 penalties on the embeddings (R3M: 1e-5 each)

The result, <out>/trunk.safetensors, is what `lmls train --weights lmls --weights-path`
takes. The tasks it saw are recorded so evaluation can stay honest.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from lmls.atomic import written_whole
from lmls.config_io import config_record
from lmls.data.augment import augment
from lmls.data.dataset import EpisodeDataset
from lmls.errors import DatasetError
from lmls.models.encoder import make_trunk
from lmls.models.weights import load_trunk_state_dict
from lmls.training.config import PretrainConfig
from lmls.training.optim import adam

__all__ = ["PretrainResult", "pretrain", "time_contrastive_loss"]


@dataclass
class PretrainResult:
    path: Path
    steps: int
    final_loss: float
    final_accuracy: float
    seconds: float


def time_contrastive_loss(
    anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, l1_weight: float, l2_weight: float
) -> tuple[torch.Tensor, dict[str, float]]:
    """R3M's TCN InfoNCE with sim = -L2 distance. Each anchor's candidates: its positive (label 0),
    its hard negative, and every other anchor's positive. (B, D) each."""
    batch = len(anchor)
    to_positives = -torch.cdist(anchor, positive)  # (B, B): [i, j] = sim(anchor_i, positive_j)
    to_negative = -(anchor - negative).norm(dim=-1, keepdim=True)  # (B, 1)
    others = to_positives.masked_fill(torch.eye(batch, dtype=torch.bool, device=anchor.device), float("-inf"))
    logits = torch.cat([to_positives.diagonal()[:, None], to_negative, others], dim=1)
    labels = torch.zeros(batch, dtype=torch.long, device=anchor.device)
    contrastive = F.cross_entropy(logits, labels)
    embeddings = torch.cat([anchor, positive, negative])
    penalty = l1_weight * embeddings.abs().sum(-1).mean() + l2_weight * (embeddings**2).sum(-1).mean()
    accuracy = (logits.argmax(1) == 0).float().mean().item()
    return contrastive + penalty, {"loss": contrastive.item(), "accuracy": accuracy}


class _Frames:
    """Anchor/positive/negative triplets drawn from the episodes of several datasets."""

    def __init__(self, config: PretrainConfig) -> None:
        self.datasets = [EpisodeDataset(p, stride=config.stride) for p in config.datasets]
        self.window = config.window
        self.episodes = [
            (d, e)
            for d, ds in enumerate(self.datasets)
            for e in range(ds.num_episodes)
            if ds.episode_length(e) > 3 * config.window
        ]
        if not self.episodes:
            raise DatasetError(
                f"no episode is longer than 3 x window = {3 * config.window} frames; lower --window or --stride"
            )
        self.tasks = sorted({ds.task(0) for ds in self.datasets})
        self.sources = [ds.reader.lmls_section().get("source", {}) for ds in self.datasets]
        shapes = {ds.image_shape for ds in self.datasets}
        if len(shapes) > 1:
            raise DatasetError(f"datasets have different image shapes {sorted(shapes)}; collect them at one size")

    def decode(self, config: PretrainConfig) -> None:
        """Decodes every dataset's frames into the shared frame cache (once the datasets have passed the checks)."""
        for ds in self.datasets:
            ds.use_frame_cache(config.cache_dir, config.progress)

    def triplets(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """(count, 3, H, W, 3) uint8: anchor, positive, hard negative."""
        out = []
        for pick in rng.integers(0, len(self.episodes), count):
            d, e = self.episodes[int(pick)]
            ds = self.datasets[d]
            length = ds.episode_length(e)
            far = 3 * self.window
            t = int(rng.integers(0, length - far))
            positive = t + int(rng.integers(1, self.window + 1))
            negative = int(rng.integers(t + far, length))
            out.append(np.stack([ds.image(e, t), ds.image(e, positive), ds.image(e, negative)]))
        return np.stack(out)


def pretrain(config: PretrainConfig) -> PretrainResult:
    from tqdm import tqdm

    device = torch.device(
        "cuda"
        if config.device == "auto" and torch.cuda.is_available()
        else ("cpu" if config.device == "auto" else config.device)
    )
    initial = load_trunk_state_dict(config.init, config.init_path)  # a bad file is refused before any decoding
    torch.manual_seed(config.seed)
    frames = _Frames(config)
    frames.decode(config)
    trunk = make_trunk(config.init, config.init_path, state=initial).to(device).train()
    optimizer = adam(trunk.parameters(), lr=config.lr)
    rng = np.random.default_rng([config.seed, 59])
    generator = torch.Generator().manual_seed(config.seed)
    out = Path(config.out)
    started, metrics = time.perf_counter(), {}
    with written_whole(out) as staged:  # an interrupted run leaves no trunk (or the old one), never half of one
        with (staged / "metrics.jsonl").open("w") as log:
            for step in tqdm(range(config.steps), desc="pretrain", unit="step", disable=not config.progress):
                batch = torch.from_numpy(frames.triplets(rng, config.batch_size))  # (B, 3, H, W, 3)
                images = augment(batch.reshape(-1, *batch.shape[2:]), config.augment, generator).to(device)
                embeddings = trunk(images).reshape(config.batch_size, 3, -1)
                loss, metrics = time_contrastive_loss(
                    embeddings[:, 0], embeddings[:, 1], embeddings[:, 2], config.l1_weight, config.l2_weight
                )
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                if step % 10 == 0 or step == config.steps - 1:
                    log.write(json.dumps({"step": step + 1, **metrics}) + "\n")
                    log.flush()
        seconds = time.perf_counter() - started
        state = {
            f"trunk.{k}": v.detach().cpu().contiguous()
            for k, v in trunk.resnet.state_dict().items()
            if not k.startswith("fc.")
        }
        save_file(state, staged / "trunk.safetensors")
        record = config_record("pretrain", config)
        record.update({"tasks": frames.tasks, "sources": frames.sources, "seconds": seconds, "final": metrics})
        (staged / "config.json").write_text(json.dumps(record, indent=2) + "\n")
    return PretrainResult(out / "trunk.safetensors", config.steps, metrics["loss"], metrics["accuracy"], seconds)
