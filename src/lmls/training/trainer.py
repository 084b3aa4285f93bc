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

import json
import os
from collections.abc import Iterator

import numpy as np
import torch
import torch.nn.functional as F

from lmls import geometry
from lmls.data.frame_stream import FrameLoader
from lmls.data.transitions import TransitionIndex, ViewNeighbours
from lmls.data.trunk_features import TrunkFeatures
from lmls.errors import ConfigError
from lmls.models.checkpoint import last_checkpoint
from lmls.models.lmls_model import LMLSModel
from lmls.training import distributed
from lmls.training.config import LMLSConfig, Precision, TrainMode
from lmls.training.losses import lmls_loss
from lmls.training.optim import adam
from lmls.training.run import TrainingRun, TrainResult, check_batch
from lmls.training.sampler import Batch, TransitionSampler

__all__ = ["train"]


class _Embedder:
    """Embeddings of frame addresses: head(trunk features), the features from `TrunkFeatures`."""

    def __init__(self, model: LMLSModel, features: TrunkFeatures, device: torch.device) -> None:
        self.model, self.features, self.device = model, features, device

    def embed(
        self, frames: np.ndarray, generator: torch.Generator, train: bool, rows: np.ndarray | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.features(frames, generator, train, rows)
        return self.model.head(features), features


def _batch_loss(
    embedder: _Embedder,
    batch: Batch,
    sampler: TransitionSampler,
    config: LMLSConfig,
    generator: torch.Generator,
    train: bool,
    rows: np.ndarray | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The LMLS loss of `batch`, or of its `rows` (a data-parallel share; the random draws are the whole batch's)."""
    device = embedder.device
    count = len(batch.frames)
    local = slice(None) if rows is None else rows
    everything = np.concatenate([batch.frames, batch.next_frames, batch.goal_frames])
    picked = None if rows is None else np.concatenate([rows, rows + count, rows + 2 * count])
    views = {}
    if batch.view_negatives is not None:
        shown, stand_in = batch.view_negatives >= 0, _view_frames(batch)
        everything = np.concatenate([everything, stand_in.reshape(-1)])
        if picked is not None:
            width = stand_in.shape[1]
            view_rows = (3 * count + rows[:, None] * width + np.arange(width)).reshape(-1)
            picked = np.concatenate([picked, view_rows])
        views["view_present"] = torch.from_numpy(shown[local]).to(device)
    z, _ = embedder.embed(everything, generator, train, picked)
    mine = count if rows is None else len(rows)
    z_t, z_next, z_goal = z[:mine], z[mine : 2 * mine], z[2 * mine : 3 * mine]
    if views:
        views["views"] = z[3 * mine :].view(mine, -1, z.shape[1])
    actions = torch.from_numpy(batch.actions[local]).to(device)
    if batch.negatives is not None:
        shared = batch.negatives.ndim == 2  # one set for the whole batch
        negatives = {"negatives": torch.from_numpy(batch.negatives if shared else batch.negatives[local]).to(device)}
    else:
        negatives = {
            "pool": torch.from_numpy(sampler.pool).to(device),
            "pool_labels": torch.from_numpy(batch.pool_labels[local]).to(device),
        }
    return lmls_loss(embedder.model.dynamics, z_t, actions, z_next, z_goal, config.loss, **negatives, **views)


def _view_frames(batch: Batch) -> np.ndarray:
    """(B, V) the frames embedded for the batch's view negatives: the goal frame stands in for a missing one
    (its logit is then left out)."""
    return np.where(batch.view_negatives >= 0, batch.view_negatives, batch.goal_frames[:, None])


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


def _set_statistics(model: LMLSModel, features: TrunkFeatures, run: TrainingRun) -> None:
    """Action statistics for F and trunk-feature statistics for the head and G, from training data."""
    index, device = run.train_index, run.device
    actions = torch.from_numpy(index.actions)
    model.dynamics.set_action_stats(actions.mean(0).to(device), actions.std(0).to(device))
    mean, std = features.statistics(np.concatenate([index.frame, index.next_frame]), run.settings.seed)
    model.head.set_feature_stats(mean, std, run.settings.encoder.std_floor)


def _accelerate(model: LMLSModel, features: TrunkFeatures, config: LMLSConfig, world: distributed.World) -> None:
    """GPU options: channels-last convolutions, SyncBatchNorm across processes, torch.compile (in place)."""
    finetune = config.run.mode is TrainMode.FINETUNE
    if finetune and world.device.type == "cuda":
        if config.channels_last:
            model.trunk.to(memory_format=torch.channels_last)
            features.channels_last = True
        if world.distributed:
            model.trunk = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model.trunk)
            features.trunk = model.trunk
    if config.compile:
        for module in (model.trunk, model.head, model.dynamics):
            module.compile()


def train(config: LMLSConfig) -> TrainResult:
    """Trains (or resumes) the LMLS run in its run folder; returns where the checkpoint is.

    Under torchrun (or with `processes` > 1, which starts the processes) every process
    trains its share of each global batch with DistributedDataParallel (`lmls.training.distributed`)."""
    if config.processes > 1 and int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        distributed.launch_local(train, config, config.processes)
        return _result_on_disk(config)
    world = distributed.setup_world(config.run.device, config.dist_timeout)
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


def _result_on_disk(config: LMLSConfig) -> TrainResult:
    """The TrainResult of a run the child processes finished (read from checkpoints/last)."""
    import json

    run_dir = config.run.folder(config.method)
    saved = json.loads((last_checkpoint(run_dir) / "config.json").read_text())
    lines = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line]
    seconds = sum(m.get("train/epoch_seconds", 0.0) for m in lines)
    rate = saved.get("samples_seen", 0) / max(seconds, 1e-9)
    return TrainResult(run_dir, run_dir / "checkpoints" / "last", int(saved["epoch"]), saved["metrics"], seconds, rate)


def _train(config: LMLSConfig, world: distributed.World) -> TrainResult:
    check_batch(world, config.optim.batch_size)
    run = TrainingRun(config, world, best_metric="val/loss_distance")
    settings, device, frozen = config.run, world.device, run.frozen
    model = LMLSModel(
        run.make_trunk(),
        settings.encoder.embedding_dim,
        geometry.action_dim(settings.encoding),
        settings.encoder.standardize_features,
    ).to(device)
    features = run.features(model.trunk)
    embedder = _Embedder(model, features, device)
    _set_statistics(model, features, run)
    _accelerate(model, features, config, world)
    views = None
    if config.sampler.view_negatives:
        views = ViewNeighbours(run.ds, run.train_episodes, TransitionSampler.VIEW_POOL)
    sampler = TransitionSampler(
        run.train_index, config.sampler, settings.goal, config.optim.batch_size, settings.seed, views
    )
    gripper_frames, gripper_labels = run.gripper_frames, run.gripper_labels
    if frozen:
        model.trunk.requires_grad_(False)
        model.trunk.eval()
    optimizer = adam([p for p in model.parameters() if p.requires_grad], lr=config.optim.lr)
    objective = distributed.wrap(model, world, unused_parameters=not len(gripper_frames))
    loader = None
    if settings.mode is TrainMode.FINETUNE and config.loader_workers > 0:
        loader = FrameLoader(run.ds.root, config.loader_workers, run.ds.camera_key)
        _keep_gripper_frames(features, loader, gripper_frames)
    generator = torch.Generator().manual_seed(settings.seed)
    state = run.resume(model, optimizer)
    if state is not None:
        sampler.load_state_dict(json.loads(state["sampler"]))
        generator.set_state(state["generator"])
    val_batch = _validation_batch(run.val_index, config, sampler) if run.val_index is not None else None
    batch_size = config.optim.batch_size
    for epoch in run.epochs():
        model.train(not frozen)
        if frozen:
            model.trunk.eval()
        totals, count, samples = {}, 0, 0
        for batch in _streamed(sampler, features, loader, world):
            rows = distributed.share(len(batch.frames), world) if world.distributed else None
            share = 1.0 if rows is None else len(rows) / len(batch.frames)

            def step(batch: Batch = batch, rows: np.ndarray | None = rows) -> tuple[torch.Tensor, dict[str, float]]:
                with torch.autocast(device.type, torch.bfloat16, enabled=config.precision is Precision.BF16):
                    loss, parts = _batch_loss(embedder, batch, sampler, config, generator, True, rows)
                    loss = loss * (1.0 if rows is None else len(rows) * world.size / len(batch.frames))
                    if len(gripper_frames):
                        pick = torch.randint(0, len(gripper_frames), (batch_size,), generator=generator).numpy()
                        mine = distributed.share(len(pick), world) if rows is not None else None
                        g_loss, g_acc = _gripper_loss(
                            embedder, gripper_frames[pick], gripper_labels[pick], generator, True, mine
                        )
                        g_scale = 1.0 if mine is None else len(mine) * world.size / len(pick)
                        loss = loss + settings.gripper_weight * g_loss * g_scale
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
        metrics = {f"train/{k}": v / count for k, v in totals.items()}
        if world.main:  # rank 0 validates, logs and writes checkpoints
            metrics.update(_validate(embedder, val_batch, sampler, config))
            frames, labels = run.val_gripper
            if len(frames):
                with torch.no_grad():
                    _, accuracy = _gripper_loss(embedder, frames, labels, generator, train=False)
                metrics["val/gripper_accuracy"] = accuracy
        training_state = {"sampler": json.dumps(sampler.state_dict()), "generator": generator.get_state()}
        run.end_epoch(epoch, metrics, samples, model, optimizer, training_state)
    return run.result()


def _streamed(
    sampler: TransitionSampler, features: TrunkFeatures, loader: FrameLoader | None, world: distributed.World
) -> Iterator[Batch]:
    """The epoch's batches; with a loader, each one's frames (this process's share) decoded ahead by its workers."""
    if loader is None:
        yield from sampler.epoch_batches()
        return
    batches = list(sampler.epoch_batches())  # the sampler's state after the epoch is the same either way

    def needed(batch: Batch) -> np.ndarray:
        rows = distributed.share(len(batch.frames), world) if world.distributed else np.arange(len(batch.frames))
        parts = [batch.frames[rows], batch.next_frames[rows], batch.goal_frames[rows]]
        if batch.view_negatives is not None:
            parts.append(_view_frames(batch)[rows].reshape(-1))
        return np.concatenate(parts)

    lists = [needed(b) for b in batches]
    for batch, frames, images in zip(batches, lists, loader.batches(lists), strict=True):
        features.provide(frames, images)
        yield batch


def _keep_gripper_frames(features: TrunkFeatures, loader: FrameLoader, frames: np.ndarray, limit: int = 4096) -> None:
    """Decodes G's labelled frames once, in memory, when there are at most `limit` (the paper: < 100)."""
    unique = np.unique(frames)
    if 0 < len(unique) <= limit:
        chunks = np.array_split(unique, max(1, len(unique) // 256))
        for chunk, images in zip(chunks, loader.batches(chunks), strict=True):
            features.provide(chunk, images, keep=True)


def _validation_batch(index: TransitionIndex, config: LMLSConfig, train_sampler: TransitionSampler) -> Batch:
    """A fixed batch of up to 512 validation transitions with fixed goals and negatives."""
    rng = np.random.default_rng([config.run.seed, 53])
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
        index.goal_frames(rows, config.run.goal, rng),
        index.actions[rows],
        negatives,
        labels,
    )


def _validate(
    embedder: _Embedder, batch: Batch | None, sampler: TransitionSampler, config: LMLSConfig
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
