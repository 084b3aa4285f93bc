"""`lmls train --method bc|ibc`: behaviour cloning and implicit BC on the same data, trunk and modes as LMLS.

Both learn from (I_t, I_g, a_t) tuples of the same episode dataset, in the same
`TrainingRun` as LMLS (split, goal modes, stride, augmentations, frozen or
fine-tuned trunk, G, checkpoints and resume). The paper's supplement gives the
defaults: Adam 1e-3, batch 64, 200 epochs (BC) or 500 (IBC), 4096
counter-example actions drawn from the training actions (IBC).

Every epoch draws its shuffle and augmentation from (seed, epoch), so a rerun
of the same command resumes from checkpoints/last to the same weights as an
uninterrupted run. checkpoints/best keeps the epoch with the lowest validation
loss (held-out episodes, centre views, fixed goals and counter-examples).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from lmls.data.transitions import TransitionIndex
from lmls.data.trunk_features import TrunkFeatures
from lmls.models.baselines import BCPolicy, IBCEnergy, make_policy_network
from lmls.training.config import BCConfig, IBCConfig
from lmls.training.optim import adam
from lmls.training.run import TrainingRun, TrainResult

__all__ = ["bc_loss", "ibc_loss", "train_bc", "train_ibc"]


# --- methods -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Objective:
    """What differs between BC and IBC around the shared step: the loss and the model info it stores."""

    loss: Callable[..., tuple[torch.Tensor, dict[str, float]]]
    """(model, f_t, f_g, actions, negatives or None) -> (loss, logged parts)."""
    info: dict[str, Any]
    """Method-specific model info (stored in the checkpoint; the loaders rebuild the network from it)."""


def bc_loss(
    model: BCPolicy, f_t: torch.Tensor, f_g: torch.Tensor, actions: torch.Tensor, negatives: torch.Tensor | None
) -> tuple[torch.Tensor, dict[str, float]]:
    loss = F.mse_loss(model(f_t, f_g), model.standardize_actions(actions))
    return loss, {"loss_action": loss.item()}


def ibc_loss(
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


# --- training ------------------------------------------------------------------------------------------------


def _negatives(
    config: BCConfig | IBCConfig, actions: np.ndarray, count: int, rng: np.random.Generator
) -> np.ndarray | None:
    """Counter-example actions: (M, |a|) shared or (count, M, |a|) per sample; None for BC."""
    negatives = getattr(config, "negatives", 0)
    if not negatives:
        return None
    shape = (negatives,) if getattr(config, "shared_negatives", True) else (count, negatives)
    return actions[rng.integers(0, len(actions), size=shape)]


def _score(
    method: _Objective,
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


def train_bc(config: BCConfig) -> TrainResult:
    """Trains (or resumes) a BC run in its run folder; returns where the checkpoint is."""
    return _train_policy(config, _Objective(bc_loss, {}))


def train_ibc(config: IBCConfig) -> TrainResult:
    """Trains (or resumes) an IBC run in its run folder; returns where the checkpoint is."""
    return _train_policy(config, _Objective(ibc_loss, {"temperature": config.temperature}))


def _train_policy(config: BCConfig | IBCConfig, method: _Objective) -> TrainResult:
    run = TrainingRun(config)
    settings, device, index = config.run, run.device, run.train_index
    info = {**run.model_info, **method.info, "method": config.method}
    info["action_low"] = index.actions.min(0).tolist()
    info["action_high"] = index.actions.max(0).tolist()
    run.model_info = info
    model = make_policy_network(config.method, run.make_trunk(), int(info["action_dim"]), info).to(device)
    features = run.features(model.trunk)
    model.inputs.set_feature_stats(*features.statistics(index.frame, settings.seed))
    actions = torch.from_numpy(index.actions)
    model.set_action_stats(actions.mean(0).to(device), actions.std(0).to(device))
    gripper_frames, gripper_labels = run.gripper_frames, run.gripper_labels
    if run.frozen:
        model.trunk.requires_grad_(False)
    optimizer = adam([p for p in model.parameters() if p.requires_grad], lr=config.optim.lr)
    run.resume(model, optimizer)
    val_batch = _validation_batch(run.val_index, config, index.actions) if run.val_index is not None else None
    batch_size = config.optim.batch_size
    for epoch in run.epochs():
        model.train(not run.frozen)
        if run.frozen:
            model.trunk.eval()
        totals, count = {}, 0
        epoch_rng = np.random.default_rng([settings.seed, 61, epoch])
        generator = torch.Generator().manual_seed(
            int(np.random.SeedSequence([settings.seed, 67, epoch]).generate_state(1)[0])
        )
        order = epoch_rng.permutation(len(index))
        for start in range(0, len(order), batch_size):
            batch = order[start : start + batch_size]
            goals = index.goal_frames(batch, settings.goal, epoch_rng)
            f_t, f_g = features(np.concatenate([index.frame[batch], goals]), generator, True).split(len(batch))
            negatives = _negatives(config, index.actions, len(batch), epoch_rng)
            loss, parts = _score(method, model, f_t, f_g, index.actions[batch], negatives)
            if len(gripper_frames):
                pick = epoch_rng.integers(0, len(gripper_frames), size=batch_size)
                g_features = features(gripper_frames[pick], generator, True)
                target = torch.from_numpy(gripper_labels[pick].astype(np.float32)).to(device)
                g_loss = F.binary_cross_entropy_with_logits(model.gripper_logits(g_features), target)
                loss = loss + settings.gripper_weight * g_loss
                parts["gripper_loss"] = g_loss.item()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            for key, value in parts.items():
                totals[key] = totals.get(key, 0.0) + value
            count += 1
        metrics = {f"train/{k}": v / count for k, v in totals.items()}
        metrics.update(_validate(model, method, features, val_batch, run.val_gripper, device))
        run.end_epoch(epoch, metrics, len(order), model, optimizer)
    return run.result()


@dataclass
class _ValidationBatch:
    frames: np.ndarray
    goals: np.ndarray
    actions: np.ndarray
    negatives: np.ndarray | None


def _validation_batch(index: TransitionIndex, config: BCConfig | IBCConfig, pool: np.ndarray) -> _ValidationBatch:
    """Up to 512 validation transitions with fixed goals and counter-examples (drawn from `pool`, the training
    actions, as in training)."""
    rng = np.random.default_rng([config.run.seed, 53])
    rows = np.sort(rng.choice(len(index), size=min(512, len(index)), replace=False))
    goals = index.goal_frames(rows, config.run.goal, rng)
    return _ValidationBatch(
        index.frame[rows], goals, index.actions[rows], _negatives(config, index.actions, len(rows), rng)
    )


def _validate(
    model: torch.nn.Module,
    method: _Objective,
    features: TrunkFeatures,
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
