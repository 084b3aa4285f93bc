"""`lmls train`: fit R, F and G to a dataset with the LMLS loss.

Modes:
- `finetune` (the paper; a GPU job at 224 px): every weight trains; images are
  decoded (from the decoded-frame cache), augmented and encoded every step.
- `frozen` (the CPU default): the trunk is fixed; its features are computed once
  per frame and per augmented view (`TrunkFeatureCache`), and only the head, F
  and G train, so the paper's 500 epochs take minutes.

G trains beside the LMLS loss with BCE on labelled frames (all of them, or a
random subset of `gripper_frames`, as the paper's fewer than 100). Every epoch
ends with validation on held-out episodes (centre crops, fixed negatives), a
line in metrics.jsonl, TensorBoard scalars and checkpoints/last; rerunning the
same command resumes from checkpoints/last exactly.
"""

from __future__ import annotations

import enum
import json
import logging
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import torch.nn.functional as F
import tyro

from lmls import geometry
from lmls.config_io import config_record, config_to_dict
from lmls.data.dataset import EpisodeDataset
from lmls.data.frame_loader import FrameLoader
from lmls.errors import ConfigError
from lmls.models.encoder import EncoderConfig, make_trunk
from lmls.models.lmls_model import LMLSModel
from lmls.training import distributed
from lmls.training.augment import AugmentConfig
from lmls.training.checkpoint import CANDIDATES_KEY, resume_state, save_checkpoint
from lmls.training.frame_features import FrameFeatures
from lmls.training.losses import LossConfig, lmls_loss
from lmls.training.optim import adam
from lmls.training.sampler import (
    Batch,
    SamplerConfig,
    TransitionIndex,
    TransitionSampler,
    labelled_frames,
    split_episodes,
)

__all__ = ["Precision", "TrainConfig", "TrainMode", "TrainResult", "describe_model", "resolve_device", "train"]

log = logging.getLogger(__name__)


class Precision(str, enum.Enum):
    FP32 = "fp32"
    """Float32 everywhere."""
    BF16 = "bf16"
    """Autocast to bfloat16 in forward passes (weights and optimiser state stay float32)."""


class TrainMode(str, enum.Enum):
    FROZEN = "frozen"
    """Fixed trunk, cached features; head, F and G train (the CPU default)."""
    FINETUNE = "finetune"
    """Every weight trains, images encoded every step (the paper; GPU)."""


@dataclass
class TrainConfig:
    """Train the LMLS encoder, dynamics and gripper classifier on a dataset."""

    dataset: Annotated[Path, tyro.conf.Positional]
    """Dataset folder written by lmls collect/import."""
    out: Path = Path("runs/train")
    """Run folder: checkpoints/, metrics.jsonl, tensorboard/."""
    mode: TrainMode = TrainMode.FROZEN
    """frozen (trunk fixed, cached features; CPU) or finetune (all weights; the paper, GPU)."""
    encoding: geometry.ActionEncoding = geometry.ActionEncoding.TRANSLATION
    """Action encoding: translation (3-d), matrix (12-d, rotation tasks) or direction (unit, authors' code)."""
    stride: int = 1
    """Use every stride-th frame (the authors used 5)."""
    # Optimisation
    epochs: int = 500
    """Passes over the training transitions (paper: 500)."""
    batch_size: int = 64
    """Transitions per step (paper: 64)."""
    lr: float = 1e-3
    """Adam learning rate (paper: 1e-3)."""
    seed: int = 0
    """Seed of the split, sampling, augmentation and initialisation."""
    views: int = 4
    """Frozen mode: augmented views cached per frame (view 0, the centre crop, is extra)."""
    gripper_frames: int | None = None
    """Labelled frames G trains on: None for all, or a random subset of this many (paper: < 100)."""
    gripper_weight: float = 1.0
    """Weight of G's BCE loss beside the LMLS loss."""
    candidates: int = 4096
    """Planner candidate actions sampled from the training actions and stored with the model (paper: 4096)."""
    # Run
    save_every: int = 50
    """Keep a checkpoints/epoch-NNNN copy every this many epochs (checkpoints/last is written every epoch)."""
    keep_checkpoints: int = 3
    """How many epoch-NNNN copies to keep (the newest)."""
    keep_best: bool = True
    """Also keep checkpoints/best: the epoch with the lowest validation InfoNCE loss (needs validation episodes)."""
    device: str = "auto"
    """cuda, cpu, or auto (cuda when present)."""
    # Scale
    processes: int = 1
    """Local data-parallel processes lmls starts itself (DDP; gloo on CPU, NCCL on GPUs). Under torchrun: 1."""
    dist_timeout: float = 300.0
    """Seconds a collective waits for the other processes before the run fails with an error (never hangs)."""
    precision: Precision = Precision.FP32
    """fp32, or bf16 (autocast; GPUs with bfloat16)."""
    channels_last: bool = False
    """Fine-tune mode on CUDA: channels-last memory format for the trunk's convolutions."""
    compile: bool = False
    """torch.compile the trunk, head and dynamics (in place; checkpoints are unchanged)."""
    progress: bool = True
    """Show progress bars."""
    cache_dir: Path | None = None
    """Where frame and feature caches live (default $LMLS_CACHE_DIR or ~/.cache/lmls)."""
    frame_cache: bool = True
    """Decode every frame once into a memory-mapped cache on disk (fast random access); off: decode on demand."""
    loader_workers: int = 0
    """Fine-tune mode: DataLoader processes decoding the next batches' frames while the model trains (streaming;
    use with --no-frame-cache for datasets too large to decode once)."""
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """Image encoder and its initial weights."""
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    """Training tuples and negatives."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights and temperature."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Input size and augmentations."""

    def __post_init__(self) -> None:
        self.mode = TrainMode(self.mode)
        self.encoding = geometry.ActionEncoding.parse(self.encoding)
        for name in ("stride", "epochs", "batch_size", "candidates", "save_every", "views"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0:
            raise ConfigError(f"lr must be > 0, got {self.lr}")
        self.precision = Precision(self.precision)
        if self.loader_workers < 0:
            raise ConfigError(f"loader_workers must be >= 0, got {self.loader_workers}")
        if self.processes < 1 or self.dist_timeout <= 0:
            raise ConfigError(f"processes must be >= 1 and dist_timeout > 0, got {self.processes}, {self.dist_timeout}")
        if self.gripper_frames is not None and self.gripper_frames < 1:
            raise ConfigError(f"gripper_frames must be >= 1 or None, got {self.gripper_frames}")


@dataclass
class TrainResult:
    """What a training run produced."""

    run_dir: Path
    checkpoint: Path
    epochs: int
    metrics: dict[str, float]
    seconds: float
    samples_per_second: float


# The fields that must agree for a run folder to be resumed.
_RESUME_FIELDS = (
    "dataset",
    "mode",
    "encoding",
    "stride",
    "batch_size",
    "lr",
    "seed",
    "views",
    "gripper_frames",
    "candidates",
    "encoder",
    "sampler",
    "loss",
    "augment",
)


def resolve_device(name: str) -> torch.device:
    """The torch device of cuda, cpu or auto (cuda when present)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class _Embedder:
    """Embeddings of frame addresses: head(trunk features), the features from `FrameFeatures`."""

    def __init__(
        self, config: TrainConfig, ds: EpisodeDataset, model: LMLSModel, device: torch.device, progress: bool = False
    ) -> None:
        self.model, self.device = model, device
        self.features = FrameFeatures(
            ds,
            model.trunk,
            config.augment,
            config.mode is TrainMode.FROZEN,
            config.views,
            config.seed,
            device,
            config.cache_dir,
            progress,
        )

    def embed(
        self, frames: np.ndarray, generator: torch.Generator, train: bool, rows: np.ndarray | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.features(frames, generator, train, rows)
        return self.model.head(features), features


def _batch_loss(
    embedder: _Embedder,
    batch: Batch,
    sampler: TransitionSampler,
    config: TrainConfig,
    generator: torch.Generator,
    train: bool,
    rows: np.ndarray | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The LMLS loss of `batch`, or of its `rows` (a data-parallel share; the random draws are the whole batch's)."""
    device = embedder.device
    count = len(batch.frames)
    everything = np.concatenate([batch.frames, batch.next_frames, batch.goal_frames])
    picked = None if rows is None else np.concatenate([rows, rows + count, rows + 2 * count])
    z, _ = embedder.embed(everything, generator, train, picked)
    z_t, z_next, z_goal = z.split(count if rows is None else len(rows))
    local = slice(None) if rows is None else rows
    actions = torch.from_numpy(batch.actions[local]).to(device)
    if batch.negatives is not None:
        shared = batch.negatives.ndim == 2  # one set for the whole batch
        negatives = {"negatives": torch.from_numpy(batch.negatives if shared else batch.negatives[local]).to(device)}
    else:
        negatives = {
            "pool": torch.from_numpy(sampler.pool).to(device),
            "pool_labels": torch.from_numpy(batch.pool_labels[local]).to(device),
        }
    return lmls_loss(embedder.model.dynamics, z_t, actions, z_next, z_goal, config.loss, **negatives)


def _gripper_loss(
    embedder: _Embedder,
    frames: np.ndarray,
    labels: np.ndarray,
    generator: torch.Generator,
    train: bool,
    rows: np.ndarray | None = None,
) -> tuple[torch.Tensor, float]:
    logits = embedder.model.gripper_logits(embedder.features(frames, generator, train, rows))
    labels = labels if rows is None else labels[rows]
    target = torch.from_numpy(labels.astype(np.float32)).to(embedder.device)
    accuracy = ((logits > 0).float() == target).float().mean().item()
    return F.binary_cross_entropy_with_logits(logits, target), accuracy


def _set_statistics(
    model: LMLSModel, embedder: _Embedder, train_index: TransitionIndex, seed: int, floor: float = 0.01
) -> None:
    """Action statistics for F and trunk-feature statistics for the head and G, from training data."""
    actions = torch.from_numpy(train_index.actions)
    model.dynamics.set_action_stats(actions.mean(0).to(embedder.device), actions.std(0).to(embedder.device))
    mean, std = embedder.features.statistics(np.concatenate([train_index.frame, train_index.next_frame]), seed)
    model.head.set_feature_stats(mean, std, floor)


def _accelerate(model: LMLSModel, embedder: _Embedder, config: TrainConfig, world: distributed.World) -> None:
    """GPU options: channels-last convolutions, SyncBatchNorm across processes, torch.compile (in place)."""
    finetune = config.mode is TrainMode.FINETUNE
    if finetune and world.device.type == "cuda":
        if config.channels_last:
            model.trunk.to(memory_format=torch.channels_last)
            embedder.features.channels_last = True
        if world.distributed:
            model.trunk = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model.trunk)
            embedder.features.trunk = model.trunk
    if config.compile:
        for module in (model.trunk, model.head, model.dynamics):
            module.compile()


def describe_model(config: TrainConfig, ds: EpisodeDataset, train_index: TransitionIndex) -> dict[str, object]:
    """What the checkpoint's model expects and what the controller needs to execute its actions."""
    steps = np.concatenate([ds.step_sizes(int(e)) for e in np.unique(train_index.episode)])
    return {
        "embedding_dim": config.encoder.embedding_dim,
        "action_dim": geometry.action_dim(config.encoding),
        "standardize_features": config.encoder.standardize_features,
        "pool_grid": config.encoder.pool_grid,
        "encoding": config.encoding.value,
        "input_size": config.augment.input_size,
        "resize_size": config.augment.resize_size,
        "stride": config.stride,
        "image_shape": list(ds.image_shape),
        "fps": ds.fps,
        "median_step_m": float(np.median(steps)),
        "source": ds.reader.lmls_section().get("source", {}),
    }


def _check_resume(run_dir: Path, config: TrainConfig) -> dict | None:
    defaults = config_to_dict(TrainConfig(dataset=config.dataset))
    return resume_state(run_dir, config_to_dict(config), defaults, _RESUME_FIELDS)


def train(config: TrainConfig) -> TrainResult:
    """Trains (or resumes) the run in config.out; returns where the checkpoint is.

    Under torchrun (or with `processes` > 1, which starts the processes) every process
    trains its share of each global batch with DistributedDataParallel (`lmls.training.distributed`)."""
    if config.processes > 1 and int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        distributed.launch_local(config, config.processes)
        return _result_on_disk(config)
    world = distributed.setup_world(config.device, config.dist_timeout)
    if config.processes > 1 and world.size != config.processes:
        distributed.finish(world)
        raise ConfigError(
            f"--processes {config.processes}, but torchrun started {world.size} processes; "
            "under torchrun leave --processes at 1 (torchrun's --nproc-per-node sets the count)"
        )
    try:
        return _train(config, world)  # every collective in it goes through distributed.guarded
    finally:
        distributed.finish(world)


def _result_on_disk(config: TrainConfig) -> TrainResult:
    """The TrainResult of a run the child processes finished (read from checkpoints/last)."""
    run_dir = Path(config.out)
    saved = json.loads((run_dir / "checkpoints" / "last" / "config.json").read_text())
    lines = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line]
    seconds = sum(m.get("train/epoch_seconds", 0.0) for m in lines)
    rate = saved.get("samples_seen", 0) / max(seconds, 1e-9)
    return TrainResult(run_dir, run_dir / "checkpoints" / "last", int(saved["epoch"]), saved["metrics"], seconds, rate)


def _train(config: TrainConfig, world: distributed.World) -> TrainResult:
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    device = world.device
    if world.distributed and config.batch_size < world.size:
        raise ConfigError(f"batch_size {config.batch_size} is smaller than the {world.size} processes; raise it")
    torch.manual_seed(config.seed)
    with distributed.main_first(world):  # rank 0 builds the frame and feature caches, the others then read them
        ds = EpisodeDataset(
            config.dataset,
            stride=config.stride,
            frame_cache=config.frame_cache,
            cache_dir=config.cache_dir,
            progress=config.progress and world.main,
        )
    train_episodes, val_episodes = split_episodes(ds.num_episodes, config.sampler.val_fraction, config.seed)
    train_index = TransitionIndex(ds, train_episodes, config.encoding)
    val_index = TransitionIndex(ds, val_episodes, config.encoding) if len(val_episodes) else None
    run_dir = Path(config.out)
    state = _check_resume(run_dir, config)
    trunk = make_trunk(config.encoder.weights, config.encoder.weights_path, config.encoder.pool_grid)
    model = LMLSModel(
        trunk, config.encoder.embedding_dim, geometry.action_dim(config.encoding), config.encoder.standardize_features
    ).to(device)
    with distributed.main_first(world):
        embedder = _Embedder(config, ds, model, device, progress=config.progress and world.main)
    _set_statistics(model, embedder, train_index, config.seed, config.encoder.std_floor)
    _accelerate(model, embedder, config, world)
    sampler = TransitionSampler(train_index, config.sampler, config.batch_size, config.seed)
    rng = np.random.default_rng([config.seed, 47])
    candidates = torch.from_numpy(
        train_index.actions[
            rng.choice(len(train_index), config.candidates, replace=len(train_index) < config.candidates)
        ]
    )
    gripper_frames, gripper_labels = labelled_frames(ds, train_episodes, config.gripper_frames, config.seed)
    val_gripper = labelled_frames(ds, val_episodes, 512, config.seed) if len(val_episodes) else (np.zeros(0), None)
    frozen = config.mode is TrainMode.FROZEN
    if frozen:
        model.trunk.requires_grad_(False)
        model.trunk.eval()
    parameters = [p for p in model.parameters() if p.requires_grad]
    optimizer = adam(parameters, lr=config.lr)
    objective = distributed.wrap(model, world, unused_parameters=not len(gripper_frames))
    loader = None
    if config.mode is TrainMode.FINETUNE and config.loader_workers > 0:
        loader = FrameLoader(ds.root, config.loader_workers, ds.camera_key)
        _keep_gripper_frames(embedder, loader, gripper_frames)
    generator = torch.Generator().manual_seed(config.seed)
    start_epoch, metrics, best = 0, {}, {"epoch": 0, "val/loss_distance": float("inf")}
    if state is not None:
        from safetensors.torch import load_file

        weights = load_file(run_dir / "checkpoints" / "last" / "model.safetensors")
        candidates = weights.pop(CANDIDATES_KEY)
        model.load_state_dict(weights)
        optimizer.load_state_dict(state["optimizer"])
        sampler.load_state_dict(json.loads(state["sampler"]))
        generator.set_state(state["generator"])
        start_epoch = int(state["epoch"])
        last_config = json.loads((run_dir / "checkpoints" / "last" / "config.json").read_text())
        metrics, best = last_config.get("metrics", {}), last_config.get("best", best)
        log.info("resuming %s from epoch %d", run_dir, start_epoch)
    elif (run_dir / "checkpoints").exists():
        raise ConfigError(f"{run_dir}: has checkpoints but no checkpoints/last to resume; choose another --out")
    distributed.check(world, start_epoch, "the epoch to resume from")
    record = config_record("train", config)
    record["world_size"] = world.size
    if world.main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(record, indent=2) + "\n")
    model_info = describe_model(config, ds, train_index)
    val_batch = _validation_batch(val_index, config, sampler) if val_index is not None else None
    writer = SummaryWriter(str(run_dir / "tensorboard")) if world.main else None
    seconds, samples = 0.0, 0
    epochs = tqdm(
        range(start_epoch, config.epochs),
        desc="train",
        unit="epoch",
        disable=not (config.progress and world.main),
        initial=start_epoch,
        total=config.epochs,
    )
    for epoch in epochs:
        model.train(not frozen)
        if frozen:
            model.trunk.eval()
        started, totals, count = time.perf_counter(), {}, 0
        for batch in _streamed(sampler, embedder, loader, world):
            rows = distributed.share(len(batch.frames), world) if world.distributed else None
            share = 1.0 if rows is None else len(rows) / len(batch.frames)

            def step(batch: Batch = batch, rows: np.ndarray | None = rows) -> tuple[torch.Tensor, dict[str, float]]:
                with torch.autocast(device.type, torch.bfloat16, enabled=config.precision is Precision.BF16):
                    loss, parts = _batch_loss(embedder, batch, sampler, config, generator, True, rows)
                    loss = loss * (1.0 if rows is None else len(rows) * world.size / len(batch.frames))
                    if len(gripper_frames):
                        pick = torch.randint(0, len(gripper_frames), (config.batch_size,), generator=generator).numpy()
                        mine = distributed.share(len(pick), world) if rows is not None else None
                        g_loss, g_acc = _gripper_loss(
                            embedder, gripper_frames[pick], gripper_labels[pick], generator, True, mine
                        )
                        g_scale = 1.0 if mine is None else len(mine) * world.size / len(pick)
                        loss = loss + config.gripper_weight * g_loss * g_scale
                        parts.update(gripper_loss=g_loss.item(), gripper_accuracy=g_acc)
                return loss, parts

            loss, parts = objective(step)
            optimizer.zero_grad(set_to_none=True)
            distributed.guarded(world, loss.backward, "the gradient all-reduce")
            optimizer.step()
            parts = distributed.mean_over_world(parts, share, world)
            for key, value in parts.items():
                totals[key] = totals.get(key, 0.0) + value
            count += 1
            samples += len(batch.frames)
        epoch_seconds = time.perf_counter() - started
        seconds += epoch_seconds
        if not world.main:
            continue  # rank 0 validates, logs and writes checkpoints
        metrics = {f"train/{k}": v / count for k, v in totals.items()}
        metrics["train/epoch_seconds"] = epoch_seconds
        metrics.update(_validate(embedder, val_batch, sampler, config))
        if len(val_gripper[0]):
            with torch.no_grad():
                _, accuracy = _gripper_loss(embedder, val_gripper[0], val_gripper[1], generator, train=False)
            metrics["val/gripper_accuracy"] = accuracy
        metrics["epoch"] = epoch + 1
        improved = metrics.get("val/loss_distance", float("inf")) < best["val/loss_distance"]
        if improved:
            best = {"epoch": epoch + 1, "val/loss_distance": metrics["val/loss_distance"]}
        for key, value in metrics.items():
            if key != "epoch" and writer is not None:
                writer.add_scalar(key, value, epoch + 1)
        with (run_dir / "metrics.jsonl").open("a") as handle:
            handle.write(json.dumps(metrics) + "\n")
        epochs.set_postfix(loss=f"{metrics['train/loss']:.3f}", top1=f"{metrics.get('val/top1', float('nan')):.2f}")
        checkpoint_config = {
            **record,
            "model": model_info,
            "epoch": epoch + 1,
            "gripper_trained": bool(len(gripper_frames)),
            "metrics": metrics,
            "best": best,
            "dataset_frames": ds.num_frames,
            "samples_seen": int(samples),
        }
        training_state = {
            "optimizer": optimizer.state_dict(),
            "sampler": json.dumps(sampler.state_dict()),
            "generator": generator.get_state(),
            "epoch": epoch + 1,
        }
        save_checkpoint(run_dir / "checkpoints" / "last", model, candidates, checkpoint_config, training_state)
        if (epoch + 1) % config.save_every == 0 or epoch + 1 == config.epochs:
            _keep_epoch_copy(run_dir, epoch + 1, config.keep_checkpoints)
        if improved and config.keep_best:
            save_checkpoint(run_dir / "checkpoints" / "best", model, candidates, checkpoint_config)
    if writer is not None:
        writer.close()
    return TrainResult(
        run_dir, run_dir / "checkpoints" / "last", config.epochs, metrics, seconds, samples / max(seconds, 1e-9)
    )


def _streamed(
    sampler: TransitionSampler, embedder: _Embedder, loader: FrameLoader | None, world: distributed.World
) -> Iterator[Batch]:
    """The epoch's batches; with a loader, each one's frames (this process's share) decoded ahead by its workers."""
    if loader is None:
        yield from sampler.epoch_batches()
        return
    batches = list(sampler.epoch_batches())  # the sampler's state after the epoch is the same either way

    def needed(batch: Batch) -> np.ndarray:
        rows = distributed.share(len(batch.frames), world) if world.distributed else np.arange(len(batch.frames))
        return np.concatenate([batch.frames[rows], batch.next_frames[rows], batch.goal_frames[rows]])

    lists = [needed(b) for b in batches]
    for batch, frames, images in zip(batches, lists, loader.batches(lists), strict=True):
        embedder.features.provide(frames, images)
        yield batch


def _keep_gripper_frames(embedder: _Embedder, loader: FrameLoader, frames: np.ndarray, limit: int = 4096) -> None:
    """Decodes G's labelled frames once, in memory, when there are at most `limit` (the paper: < 100)."""
    unique = np.unique(frames)
    if 0 < len(unique) <= limit:
        chunks = np.array_split(unique, max(1, len(unique) // 256))
        for chunk, images in zip(chunks, loader.batches(chunks), strict=True):
            embedder.features.provide(chunk, images, keep=True)


def _keep_epoch_copy(run_dir: Path, epoch: int, keep: int) -> None:
    folder = run_dir / "checkpoints"
    shutil.copytree(folder / "last", folder / f"epoch-{epoch:04d}", dirs_exist_ok=True)
    copies = sorted(folder.glob("epoch-*"))
    for old in copies[: max(len(copies) - keep, 0)]:
        shutil.rmtree(old)


def _validation_batch(index: TransitionIndex, config: TrainConfig, train_sampler: TransitionSampler) -> Batch:
    """A fixed batch of up to 512 validation transitions with fixed goals and negatives."""
    rng = np.random.default_rng([config.seed, 53])
    rows = np.sort(rng.choice(len(index), size=min(512, len(index)), replace=False))
    negatives = labels = None
    if train_sampler.pool is None:
        pool = train_sampler.index.actions
        count = config.sampler.negatives
        shape = (count,) if config.sampler.shared_negatives else (len(rows), count)
        negatives = pool[rng.integers(0, len(pool), size=shape)]
    else:
        labels = train_sampler.pool_labels(index.actions[rows])
    return Batch(
        index.frame[rows],
        index.next_frame[rows],
        index.goal_frames(rows, config.sampler.goal, rng),
        index.actions[rows],
        negatives,
        labels,
    )


def _validate(
    embedder: _Embedder, batch: Batch | None, sampler: TransitionSampler, config: TrainConfig
) -> dict[str, float]:
    if batch is None:
        return {}
    embedder.model.eval()
    out: dict[str, float] = {}
    with torch.no_grad():
        for start in range(0, len(batch.frames), 128):
            part = slice(start, start + 128)
            sub = Batch(
                batch.frames[part],
                batch.next_frames[part],
                batch.goal_frames[part],
                batch.actions[part],
                batch.negatives if batch.negatives is None or batch.negatives.ndim == 2 else batch.negatives[part],
                None if batch.pool_labels is None else batch.pool_labels[part],
            )
            _, parts = _batch_loss(embedder, sub, sampler, config, torch.Generator(), train=False)
            weight = len(sub.frames) / len(batch.frames)
            for key, value in parts.items():
                out[f"val/{key}"] = out.get(f"val/{key}", 0.0) + weight * value
    return out
