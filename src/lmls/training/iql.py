"""`lmls train --method iql`: implicit Q-learning with d3rlpy on trunk-feature embeddings (paper, supplement).

The observation of a transition is s_t = [P f(I_t); P f(I_g)]: the trunk
features of the current frame and of the episode's goal frame (its last
frame, which the rewards refer to), standardised with training statistics and
projected onto their first `pca_dim` principal components (fit on training
frames), so d3rlpy's MLPs see a compact vector. Frozen trunk, centre views.

Rewards are the paper's sparse events, derived from the simulator state stored
with collected data (`observation.environment_state`, `next.success`):

    r_t = +2 if the state reached by a_t solves the task,
          +1 if instead the end effector is within `reach_radius` of the object,
           0 otherwise;   the episode's last transition is terminal.

d3rlpy's IQL (expectile 0.7, weight temperature 3, 2 critics) trains for
`steps` gradient steps (paper: 500k). Its actor and every lmls part (trunk,
statistics, projection, gripper classifier) go into one model.safetensors;
d3rlpy's own config is saved as JSON, so loading unpickles nothing.
"""

from __future__ import annotations

import logging
import random

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from lmls.data.config import GoalMode
from lmls.data.dataset import EpisodeDataset
from lmls.errors import DatasetError
from lmls.models.baselines import IQLPolicy, import_d3rlpy
from lmls.training.config import IQLConfig
from lmls.training.optim import adam
from lmls.training.run import TrainingRun, TrainResult

__all__ = ["check_reward_features", "event_rewards", "train_iql"]

log = logging.getLogger(__name__)

STATE_KEY = "observation.environment_state"
SUCCESS_KEY = "next.success"


def check_reward_features(ds: EpisodeDataset) -> None:
    """Refuses a dataset without the simulator state the reward events come from."""
    missing = [k for k in (STATE_KEY, SUCCESS_KEY) if k not in ds.reader.features]
    if missing:
        raise DatasetError(
            f"{ds.root / 'meta' / 'info.json'}: no {', '.join(missing)} feature, so the reward events (object "
            "reached, task solved) cannot be derived; IQL needs a dataset from `lmls collect`"
        )


def event_rewards(ds: EpisodeDataset, episode: int, reach_radius: float, reach: float, goal: float) -> np.ndarray:
    """(T - 1,) rewards of the sub-sampled transitions of `episode`, from the stored simulator state."""
    check_reward_features(ds)
    state = ds.reader.episode_column(episode, STATE_KEY)
    if state.ndim != 2 or state.shape[1] < 7:
        raise DatasetError(
            f"{ds.root / 'meta' / 'info.json'}: {STATE_KEY} has shape {state.shape[1:]}; the reward events need "
            "Meta-World's layout (hand xyz at 0:3, object xyz at 4:7)"
        )
    solved_after = ds.reader.episode_column(episode, SUCCESS_KEY).astype(bool)  # row j: solved after step j
    solved = np.concatenate([[False], solved_after[:-1]])  # solved in state j
    reached = np.linalg.norm(state[:, 0:3] - state[:, 4:7], axis=1) < reach_radius
    after = np.arange(1, ds.episode_length(episode)) * ds.stride  # raw state reached by each transition
    return np.where(solved[after], goal, np.where(reached[after], reach, 0.0)).astype(np.float32)


def _projection(features: torch.Tensor, k: int, seed: int) -> torch.Tensor:
    """(F, k) principal directions of standardised features (the identity when k >= F)."""
    if k >= features.shape[1]:
        return torch.eye(features.shape[1])
    torch.manual_seed(seed)
    _, _, v = torch.pca_lowrank(features, q=min(k + 8, *features.shape), center=True, niter=4)
    return v[:, :k].contiguous()


def _fit_gripper(
    policy: IQLPolicy, features: torch.Tensor, labels: np.ndarray, seed: int, steps: int = 500
) -> dict[str, float]:
    """Trains G with BCE on standardised features (Adam 1e-3, batch 64); returns its training accuracy."""
    if not len(labels):
        return {}
    generator = torch.Generator().manual_seed(seed)
    target = torch.from_numpy(labels.astype(np.float32))
    optimizer = adam(policy.gripper.parameters(), lr=1e-3)
    for _ in range(steps):
        pick = torch.randint(0, len(target), (64,), generator=generator)
        loss = F.binary_cross_entropy_with_logits(policy.gripper_logits(features[pick]), target[pick])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        accuracy = ((policy.gripper_logits(features) > 0).float() == target).float().mean().item()
    return {"train/gripper_accuracy": accuracy}


def _rng_state() -> dict:
    """The global generators d3rlpy draws from (numpy's for its batches, torch's, Python's), as tensors and
    primitives for training_state.pt."""
    kind, keys, position, has_gauss, gauss = np.random.get_state()
    return {
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "position": int(position),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "torch": torch.get_rng_state(),
        "python": random.getstate(),
    }  # fmt: skip


def _set_rng_state(state: dict) -> None:
    numpy = state["numpy"]
    keys = numpy["keys"].numpy().astype(np.uint32)
    np.random.set_state((numpy["kind"], keys, numpy["position"], numpy["has_gauss"], numpy["gauss"]))
    torch.set_rng_state(state["torch"])
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))


def _d3rlpy_state(algo) -> dict:
    """Every network and optimizer of d3rlpy's IQL (critics, their targets, value function, actor, optimizers)."""
    modules = algo.impl.modules.create_checkpointer(algo.impl.device).modules
    return {name: module.state_dict() for name, module in modules.items()}


def _load_d3rlpy_state(algo, state: dict) -> None:
    modules = algo.impl.modules.create_checkpointer(algo.impl.device).modules
    for name, module in modules.items():
        module.load_state_dict(state[name])


def train_iql(config: IQLConfig) -> TrainResult:
    """Builds the offline dataset and trains (or resumes) IQL with d3rlpy, a checkpoint per epoch of
    `steps_per_epoch` gradient steps; a rerun of the same command resumes from checkpoints/last to the same
    weights as an uninterrupted run, and more `steps` continue a finished run."""
    d3rlpy = import_d3rlpy()

    run = TrainingRun(config, epochs=config.epochs, check=check_reward_features)
    settings, ds, index = config.run, run.ds, run.train_index
    rewards = np.concatenate(
        [
            event_rewards(ds, int(e), config.reach_radius, config.reach_reward, config.goal_reward)
            for e in run.train_episodes
            if ds.episode_length(int(e)) >= 2
        ]
    )
    trunk = run.make_trunk()
    algo_device = "cuda:0" if run.device.type == "cuda" else "cpu:0"
    features = run.features(trunk, views=0)  # IQL reads centre views only
    generator = torch.Generator()
    centre = torch.cat(
        [features(index.frame[i : i + 512], generator, train=False) for i in range(0, len(index), 512)]
    ).cpu()
    goal_frames = index.goal_frames(np.arange(len(index)), GoalMode.LAST, np.random.default_rng(0))
    goals = torch.cat(
        [features(goal_frames[i : i + 512], generator, train=False) for i in range(0, len(index), 512)]
    ).cpu()
    policy = IQLPolicy(trunk.cpu(), config.pca_dim, nn.Identity())  # d3rlpy's actor replaces it once built
    policy.inputs.set_feature_stats(centre.mean(0), centre.std(0))
    policy.pca_basis = _projection(policy.inputs.standardize(centre), config.pca_dim, settings.seed)
    with torch.no_grad():
        observations = policy.observe(centre, goals).numpy().astype(np.float32)
    terminals = np.zeros(len(index), np.float32)
    terminals[np.flatnonzero(np.diff(index.episode, append=-1) != 0)] = 1.0  # each episode's last transition
    actions = index.actions
    scaler_std = observations.std(0) + 1e-6
    algo_config = d3rlpy.algos.IQLConfig(
        batch_size=config.batch_size,
        gamma=config.gamma,
        expectile=config.expectile,
        weight_temp=config.weight_temp,
        actor_learning_rate=config.lr,
        critic_learning_rate=config.lr,
        observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(mean=observations.mean(0), std=scaler_std),
        action_scaler=d3rlpy.preprocessing.MinMaxActionScaler(
            minimum=actions.min(0) - 1e-6, maximum=actions.max(0) + 1e-6
        ),
    )
    # d3rlpy's fit, step for step (seed, build from one sampled transition, then sample and update), written out
    # so that each epoch can be checkpointed with the generators it draws from
    d3rlpy.seed(settings.seed)
    algo = algo_config.create(device=algo_device)
    dataset = d3rlpy.dataset.MDPDataset(observations, actions, rewards, terminals)
    algo.build_with_dataset(dataset)
    policy.actor = algo.impl.modules.policy
    labelled, labels = run.gripper_frames, run.gripper_labels
    gripper_features = (
        torch.cat([features(labelled[i : i + 512], generator, False) for i in range(0, len(labelled), 512)]).cpu()
        if len(labelled)
        else torch.zeros(0, trunk.feature_dim)
    )
    gripper_metrics = _fit_gripper(policy, gripper_features, labels, settings.seed)  # G does not depend on IQL
    run.model_info = {
        **run.model_info,
        "method": "iql",
        "pca_dim": int(policy.pca_basis.shape[1]),  # fewer than asked when there are fewer frames
        "observation_dim": int(observations.shape[1]),
        "d3rlpy_config": algo_config.serialize_to_dict(),
    }
    summary = {
        **gripper_metrics,
        "train/reward_mean": float(rewards.mean()),
        "train/reward_goal_share": float((rewards == config.goal_reward).mean()),
    }
    saved = run.resume(policy, None)
    if saved is not None:
        _load_d3rlpy_state(algo, saved["d3rlpy"])
        _set_rng_state(saved["rng"])
        algo.set_grad_step(int(saved["grad_step"]))
    for epoch in run.epochs():
        steps = min(config.steps_per_epoch, config.steps - epoch * config.steps_per_epoch)
        losses: dict[str, list[float]] = {}
        for _ in range(steps):
            for name, value in algo.update(dataset.sample_transition_batch(config.batch_size)).items():
                losses.setdefault(name, []).append(float(value))
        metrics = {f"train/{name}": float(np.mean(values)) for name, values in losses.items()}
        state = {"d3rlpy": _d3rlpy_state(algo), "rng": _rng_state(), "grad_step": int(algo.grad_step)}
        run.end_epoch(epoch, metrics, steps * config.batch_size, policy, None, state, summary)
    result = run.result()
    result.metrics = {**result.metrics, **summary}
    return result
