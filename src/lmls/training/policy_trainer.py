"""`lmls baseline bc|ibc`: behaviour cloning and implicit BC on the same data, trunk and modes as LMLS.

Both learn from (I_t, I_g, a_t) tuples of the same episode dataset, split by
episode with the same seed as `lmls train`, with the same goal modes, frame
stride, augmentations and training modes (frozen: cached trunk features shared
with LMLS runs on the same data; finetune: every weight trains). The paper's
supplement gives the defaults: Adam 1e-3, batch 64, 200 epochs (BC) or 500
(IBC), 4096 counter-example actions drawn from the training actions (IBC).

Every epoch draws its shuffle and augmentation from (seed, epoch), so a rerun
of the same command resumes from checkpoints/last to the same weights as an
uninterrupted run. checkpoints/best keeps the epoch with the lowest validation
loss (held-out episodes, centre views, fixed goals and counter-examples).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
import tyro

from lmls import geometry
from lmls.config_io import config_record, config_to_dict
from lmls.data.dataset import EpisodeDataset
from lmls.errors import ConfigError, LmlsError
from lmls.models.encoder import EncoderConfig, Trunk, make_trunk
from lmls.models.policies import BCPolicy, IBCEnergy
from lmls.registry import Registry
from lmls.training.augment import AugmentConfig
from lmls.training.checkpoint import (
    CANDIDATES_KEY,
    load_weights,
    resolve_checkpoint,
    resume_state,
    save_checkpoint,
)
from lmls.training.frame_features import FrameFeatures
from lmls.training.optim import adam
from lmls.training.sampler import GoalMode, TransitionIndex, labelled_frames, split_episodes
from lmls.training.trainer import TrainMode, TrainResult, describe_model, resolve_device

__all__ = ["POLICY_METHODS", "BCConfig", "IBCConfig", "PolicyTrainConfig", "load_policy", "train_policy"]


@dataclass
class PolicyTrainConfig:
    """What every supervised baseline shares with `lmls train`."""

    method: ClassVar[str] = ""

    dataset: Annotated[Path, tyro.conf.Positional]
    """Dataset folder written by lmls collect/import."""
    out: Path = Path("runs/baseline")
    """Run folder: checkpoints/, metrics.jsonl."""
    mode: TrainMode = TrainMode.FROZEN
    """frozen (trunk fixed, cached features; CPU) or finetune (all weights; GPU)."""
    encoding: geometry.ActionEncoding = geometry.ActionEncoding.TRANSLATION
    """Action encoding: translation (3-d), matrix (12-d) or direction (unit)."""
    stride: int = 1
    """Use every stride-th frame (the authors used 5)."""
    goal: GoalMode = GoalMode.LAST
    """Goal image: the episode's last frame (paper) or a random later frame (the authors' code)."""
    val_fraction: float = 0.1
    """Share of episodes held out for validation (split by episode, as lmls train with the same seed)."""
    epochs: int = 200
    """Passes over the training transitions."""
    batch_size: int = 64
    """Transitions per step (paper: 64)."""
    lr: float = 1e-3
    """Adam learning rate (paper: 1e-3)."""
    seed: int = 0
    """Seed of the split, shuffles, augmentation and initialisation."""
    views: int = 4
    """Frozen mode: augmented views cached per frame (the same as lmls train's, so the cache is shared)."""
    gripper_frames: int | None = None
    """Labelled frames G trains on: None for all, or a random subset of this many."""
    gripper_weight: float = 1.0
    """Weight of G's BCE loss beside the action loss."""
    candidates: int = 4096
    """Training actions stored with the model (IBC's dataset argmin, the random baseline)."""
    keep_best: bool = True
    """Also keep checkpoints/best: the epoch with the lowest validation loss."""
    device: str = "auto"
    """cuda, cpu, or auto (cuda when present)."""
    progress: bool = True
    """Show progress bars."""
    cache_dir: Path | None = None
    """Where frame and feature caches live (default $LMLS_CACHE_DIR or ~/.cache/lmls)."""
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """Image trunk and its initial weights (embedding_dim is unused by BC)."""
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Input size and augmentations."""

    def __post_init__(self) -> None:
        self.mode = TrainMode(self.mode)
        self.encoding = geometry.ActionEncoding.parse(self.encoding)
        self.goal = GoalMode(self.goal)
        for name in ("stride", "epochs", "batch_size", "candidates", "views"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.lr <= 0 or not 0.0 <= self.val_fraction < 1.0:
            raise ConfigError(f"lr must be > 0 and val_fraction in [0, 1), got {self.lr} and {self.val_fraction}")


@dataclass
class BCConfig(PolicyTrainConfig):
    """Behaviour cloning: regress a_t from (I_t, I_g) with MSE (paper: 200 epochs)."""

    method: ClassVar[str] = "bc"
    out: Path = Path("runs/bc")
    """Run folder: checkpoints/, metrics.jsonl."""


@dataclass
class IBCConfig(PolicyTrainConfig):
    """Implicit BC: an energy over actions, InfoNCE against sampled counter-examples (paper: 500 epochs)."""

    method: ClassVar[str] = "ibc"
    out: Path = Path("runs/ibc")
    """Run folder: checkpoints/, metrics.jsonl."""
    epochs: int = 500
    """Passes over the training transitions (paper: 500)."""
    negatives: int = 4096
    """Counter-example actions per sample, drawn from the training actions (paper: 4096)."""
    shared_negatives: bool = True
    """Draw one set of counter-examples per batch and share it (cheap on a CPU) rather than one per sample."""
    temperature: float = 1.0
    """tau dividing the cosines (1: raw cosines, as the paper's IBC loss)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.negatives < 1 or self.temperature <= 0:
            raise ConfigError(f"negatives must be >= 1 and temperature > 0, got {self.negatives}, {self.temperature}")


# --- methods -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PolicyMethod:
    """How one baseline builds its network and scores a batch."""

    config: type
    build: Callable[[Trunk, int, dict[str, Any]], torch.nn.Module]
    """(trunk, action_dim, model info) -> the network."""
    loss: Callable[..., tuple[torch.Tensor, dict[str, float]]]
    """(model, f_t, f_g, actions, negatives or None) -> (loss, logged parts)."""
    info: Callable[[Any], dict[str, Any]]
    """Method-specific model info from the config (stored in the checkpoint)."""


def _bc_loss(
    model: BCPolicy, f_t: torch.Tensor, f_g: torch.Tensor, actions: torch.Tensor, negatives: torch.Tensor | None
) -> tuple[torch.Tensor, dict[str, float]]:
    loss = F.mse_loss(model(f_t, f_g), model.standardize_actions(actions))
    return loss, {"loss_action": loss.item()}


def _ibc_loss(
    model: IBCEnergy, f_t: torch.Tensor, f_g: torch.Tensor, actions: torch.Tensor, negatives: torch.Tensor | None
) -> tuple[torch.Tensor, dict[str, float]]:
    assert negatives is not None
    e = model.image_embedding(f_t, f_g)
    positive = -model.energies(e, actions[:, None, :])  # (B, 1)
    counter = -model.energies(e, negatives)  # (B, M)
    logits = torch.cat([positive, counter], dim=1)
    target = torch.zeros(len(logits), dtype=torch.long, device=logits.device)
    loss = F.cross_entropy(logits, target)
    top1 = (logits.argmax(1) == 0).float().mean().item()
    return loss, {"loss_action": loss.item(), "top1": top1}


POLICY_METHODS: Registry[PolicyMethod] = Registry("baseline")
POLICY_METHODS.add(
    "bc",
    PolicyMethod(BCConfig, lambda trunk, action_dim, info: BCPolicy(trunk, action_dim), _bc_loss, lambda c: {}),
)
POLICY_METHODS.add(
    "ibc",
    PolicyMethod(
        IBCConfig,
        lambda trunk, action_dim, info: IBCEnergy(
            trunk, action_dim, int(info["embedding_dim"]), float(info["temperature"])
        ),
        _ibc_loss,
        lambda c: {"temperature": c.temperature},
    ),
)


# --- training ------------------------------------------------------------------------------------------------

# Fields that must agree for a run folder to be resumed (epochs may grow).
_RESUME_FIELDS = (
    "dataset",
    "mode",
    "encoding",
    "stride",
    "goal",
    "val_fraction",
    "batch_size",
    "lr",
    "seed",
    "views",
    "gripper_frames",
    "gripper_weight",
    "candidates",
    "encoder",
    "augment",
    "negatives",
    "shared_negatives",
    "temperature",
)


def _negatives(
    config: PolicyTrainConfig, actions: np.ndarray, count: int, rng: np.random.Generator
) -> np.ndarray | None:
    """Counter-example actions: (M, |a|) shared or (count, M, |a|) per sample; None for BC."""
    negatives = getattr(config, "negatives", 0)
    if not negatives:
        return None
    shape = (negatives,) if getattr(config, "shared_negatives", True) else (count, negatives)
    return actions[rng.integers(0, len(actions), size=shape)]


def _score(
    method: PolicyMethod,
    model: torch.nn.Module,
    f_t: torch.Tensor,
    f_g: torch.Tensor,
    actions: np.ndarray,
    negatives: np.ndarray | None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The method's loss on a batch of features, with its actions and counter-examples moved to the device."""
    device = f_t.device
    to = None if negatives is None else torch.from_numpy(negatives).to(device)
    return method.loss(model, f_t, f_g, torch.from_numpy(actions).to(device), to)


def _check_resume(run_dir: Path, config: PolicyTrainConfig) -> dict | None:
    last = run_dir / "checkpoints" / "last"
    if not (last / "config.json").is_file():
        if (run_dir / "checkpoints").exists():
            raise ConfigError(f"{run_dir}: has checkpoints but no checkpoints/last to resume; choose another --out")
        return None
    saved = json.loads((last / "config.json").read_text())
    if saved.get("method") != config.method:
        raise ConfigError(f"{run_dir}: holds a {saved.get('method')} run, not {config.method}; choose another --out")
    defaults = config_to_dict(type(config)(dataset=config.dataset))
    return resume_state(run_dir, config_to_dict(config), defaults, _RESUME_FIELDS)


def train_policy(config: PolicyTrainConfig) -> TrainResult:
    """Trains (or resumes) a BC or IBC run in config.out; returns where the checkpoint is."""
    from tqdm import tqdm

    method = POLICY_METHODS.get(config.method)
    device = resolve_device(config.device)
    torch.manual_seed(config.seed)
    ds = EpisodeDataset(
        config.dataset, stride=config.stride, frame_cache=True, cache_dir=config.cache_dir, progress=config.progress
    )
    train_episodes, val_episodes = split_episodes(ds.num_episodes, config.val_fraction, config.seed)
    train_index = TransitionIndex(ds, train_episodes, config.encoding)
    val_index = TransitionIndex(ds, val_episodes, config.encoding) if len(val_episodes) else None
    run_dir = Path(config.out)
    state = _check_resume(run_dir, config)
    info = {**describe_model(config, ds, train_index), **method.info(config), "method": config.method}
    action_dim = int(info["action_dim"])
    info["action_low"] = train_index.actions.min(0).tolist()
    info["action_high"] = train_index.actions.max(0).tolist()
    trunk = make_trunk(config.encoder.weights, config.encoder.weights_path, config.encoder.pool_grid)
    model = method.build(trunk, action_dim, info).to(device)
    frozen = config.mode is TrainMode.FROZEN
    features = FrameFeatures(
        ds, model.trunk, config.augment, frozen, config.views, config.seed, device, config.cache_dir, config.progress
    )
    model.inputs.set_feature_stats(*features.statistics(train_index.frame, config.seed))
    actions = torch.from_numpy(train_index.actions)
    model.set_action_stats(actions.mean(0).to(device), actions.std(0).to(device))
    rng = np.random.default_rng([config.seed, 47])  # the same draw as lmls train's candidates
    rows = rng.choice(len(train_index), config.candidates, replace=len(train_index) < config.candidates)
    candidates = torch.from_numpy(train_index.actions[rows])
    gripper_frames, gripper_labels = labelled_frames(ds, train_episodes, config.gripper_frames, config.seed)
    val_gripper = labelled_frames(ds, val_episodes, 512, config.seed) if len(val_episodes) else (np.zeros(0), None)
    if frozen:
        model.trunk.requires_grad_(False)
    optimizer = adam([p for p in model.parameters() if p.requires_grad], lr=config.lr)
    start_epoch, metrics, best = 0, {}, {"epoch": 0, "val/loss": float("inf")}
    if state is not None:
        from safetensors.torch import load_file

        weights = load_file(run_dir / "checkpoints" / "last" / "model.safetensors")
        weights.pop(CANDIDATES_KEY)
        model.load_state_dict(weights)
        optimizer.load_state_dict(state["optimizer"])
        start_epoch = int(state["epoch"])
        last = json.loads((run_dir / "checkpoints" / "last" / "config.json").read_text())
        metrics, best = last.get("metrics", {}), last.get("best", best)
    run_dir.mkdir(parents=True, exist_ok=True)
    record = {**config_record(f"baseline {config.method}", config), "method": config.method}
    (run_dir / "config.json").write_text(json.dumps(record, indent=2) + "\n")
    val_batch = _validation_batch(val_index, config, train_index.actions) if val_index is not None else None
    seconds, samples = 0.0, 0
    bar = tqdm(
        range(start_epoch, config.epochs),
        desc=f"train {config.method}",
        unit="epoch",
        disable=not config.progress,
        initial=start_epoch,
        total=config.epochs,
    )
    for epoch in bar:
        model.train(not frozen)
        if frozen:
            model.trunk.eval()
        started, totals, count = time.perf_counter(), {}, 0
        epoch_rng = np.random.default_rng([config.seed, 61, epoch])
        generator = torch.Generator().manual_seed(
            int(np.random.SeedSequence([config.seed, 67, epoch]).generate_state(1)[0])
        )
        order = epoch_rng.permutation(len(train_index))
        for start in range(0, len(order), config.batch_size):
            batch = order[start : start + config.batch_size]
            goals = train_index.goal_frames(batch, config.goal, epoch_rng)
            f_t, f_g = features(np.concatenate([train_index.frame[batch], goals]), generator, True).split(len(batch))
            negatives = _negatives(config, train_index.actions, len(batch), epoch_rng)
            loss, parts = _score(method, model, f_t, f_g, train_index.actions[batch], negatives)
            if len(gripper_frames):
                pick = epoch_rng.integers(0, len(gripper_frames), size=config.batch_size)
                g_features = features(gripper_frames[pick], generator, True)
                target = torch.from_numpy(gripper_labels[pick].astype(np.float32)).to(device)
                g_loss = F.binary_cross_entropy_with_logits(model.gripper_logits(g_features), target)
                loss = loss + config.gripper_weight * g_loss
                parts["gripper_loss"] = g_loss.item()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            for key, value in parts.items():
                totals[key] = totals.get(key, 0.0) + value
            count += 1
            samples += len(batch)
        epoch_seconds = time.perf_counter() - started
        seconds += epoch_seconds
        metrics = {f"train/{k}": v / count for k, v in totals.items()}
        metrics["train/epoch_seconds"] = epoch_seconds
        metrics.update(_validate(model, method, features, val_batch, val_gripper, device))
        metrics["epoch"] = epoch + 1
        improved = metrics.get("val/loss", float("inf")) < best["val/loss"]
        if improved:
            best = {"epoch": epoch + 1, "val/loss": metrics["val/loss"]}
        with (run_dir / "metrics.jsonl").open("a") as handle:
            handle.write(json.dumps(metrics) + "\n")
        bar.set_postfix(loss=f"{metrics['train/loss_action']:.3f}", val=f"{metrics.get('val/loss', float('nan')):.3f}")
        checkpoint_config = {
            **record,
            "model": info,
            "epoch": epoch + 1,
            "gripper_trained": bool(len(gripper_frames)),
            "metrics": metrics,
            "best": best,
        }
        training_state = {"optimizer": optimizer.state_dict(), "epoch": epoch + 1}
        save_checkpoint(run_dir / "checkpoints" / "last", model, candidates, checkpoint_config, training_state)
        if improved and config.keep_best:
            save_checkpoint(run_dir / "checkpoints" / "best", model, candidates, checkpoint_config)
    return TrainResult(
        run_dir, run_dir / "checkpoints" / "last", config.epochs, metrics, seconds, samples / max(seconds, 1e-9)
    )


@dataclass
class _ValidationBatch:
    frames: np.ndarray
    goals: np.ndarray
    actions: np.ndarray
    negatives: np.ndarray | None


def _validation_batch(index: TransitionIndex, config: PolicyTrainConfig, pool: np.ndarray) -> _ValidationBatch:
    """Up to 512 validation transitions with fixed goals and counter-examples (drawn from `pool`, the training
    actions, as in training)."""
    rng = np.random.default_rng([config.seed, 53])
    rows = np.sort(rng.choice(len(index), size=min(512, len(index)), replace=False))
    goals = index.goal_frames(rows, config.goal, rng)
    return _ValidationBatch(
        index.frame[rows], goals, index.actions[rows], _negatives(config, index.actions, len(rows), rng)
    )


def _validate(
    model: torch.nn.Module,
    method: PolicyMethod,
    features: FrameFeatures,
    batch: _ValidationBatch | None,
    gripper: tuple[np.ndarray, np.ndarray | None],
    device: torch.device,
) -> dict[str, float]:
    out: dict[str, float] = {}
    model.eval()
    with torch.no_grad():
        if batch is not None:
            for start in range(0, len(batch.frames), 128):
                part = slice(start, start + 128)
                f_t = features(batch.frames[part], torch.Generator(), train=False)
                f_g = features(batch.goals[part], torch.Generator(), train=False)
                negatives = batch.negatives
                if negatives is not None and negatives.ndim == 3:
                    negatives = negatives[part]
                _, parts = _score(method, model, f_t, f_g, batch.actions[part], negatives)
                weight = len(f_t) / len(batch.frames)
                for key, value in parts.items():
                    name = "val/loss" if key == "loss_action" else f"val/{key}"
                    out[name] = out.get(name, 0.0) + weight * value
        frames, labels = gripper
        if len(frames):
            logits = model.gripper_logits(features(frames, torch.Generator(), train=False))
            target = torch.from_numpy(labels.astype(np.float32)).to(device)
            out["val/gripper_accuracy"] = ((logits > 0).float() == target).float().mean().item()
    return out


def load_policy(path: Path | str, device: torch.device | str = "cpu") -> tuple[torch.nn.Module, torch.Tensor, dict]:
    """(BC or IBC network in eval mode, stored training actions, config dict) from a checkpoint or run folder."""

    folder = resolve_checkpoint(Path(path))
    saved = json.loads((folder / "config.json").read_text())
    name = saved.get("method", "lmls")
    if name not in POLICY_METHODS:
        raise LmlsError(
            f"{folder / 'config.json'}: a {name} checkpoint, not BC or IBC; valid: {POLICY_METHODS.names()}"
        )
    info = saved["model"]
    model = POLICY_METHODS.get(name).build(Trunk(int(info.get("pool_grid", 1))), int(info["action_dim"]), info)
    candidates = load_weights(folder, model)
    return model.to(device).eval(), candidates.to(device), saved
