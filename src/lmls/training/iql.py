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

import json
import logging
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from lmls.data.config import GoalMode
from lmls.data.dataset import EpisodeDataset
from lmls.errors import ConfigError, DatasetError
from lmls.models.baselines import IQLPolicy, import_d3rlpy
from lmls.models.checkpoint import last_checkpoint
from lmls.training.checkpoint import save_epoch
from lmls.training.config import IQLConfig
from lmls.training.optim import adam
from lmls.training.run import TrainingRun, TrainResult

__all__ = ["event_rewards", "train_iql"]

log = logging.getLogger(__name__)

STATE_KEY = "observation.environment_state"
SUCCESS_KEY = "next.success"


def event_rewards(ds: EpisodeDataset, episode: int, reach_radius: float, reach: float, goal: float) -> np.ndarray:
    """(T - 1,) rewards of the sub-sampled transitions of `episode`, from the stored simulator state."""
    missing = [k for k in (STATE_KEY, SUCCESS_KEY) if k not in ds.reader.features]
    if missing:
        raise DatasetError(
            f"{ds.root / 'meta' / 'info.json'}: no {', '.join(missing)} feature, so the reward events (object "
            "reached, task solved) cannot be derived; IQL needs a dataset from `lmls collect`"
        )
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


def train_iql(config: IQLConfig) -> TrainResult:
    """Builds the offline dataset, trains IQL with d3rlpy and writes checkpoints/last."""
    d3rlpy = import_d3rlpy()

    started = time.perf_counter()
    folder = config.run.folder(config.method)
    saved = last_checkpoint(folder) / "config.json"
    if saved.is_file():  # IQL trains in one go (d3rlpy's fit): a finished run is kept, not continued
        method = json.loads(saved.read_text()).get("method", "lmls")
        held = "a trained IQL run" if method == "iql" else f"a {method} run"
        raise ConfigError(f"{folder}: already holds {held}; choose another --out or delete it")
    run = TrainingRun(config, epochs=config.steps)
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
    features = run.features(trunk)
    generator = torch.Generator()
    centre = torch.cat(
        [features(index.frame[i : i + 512], generator, train=False) for i in range(0, len(index), 512)]
    ).cpu()
    goal_frames = index.goal_frames(np.arange(len(index)), GoalMode.LAST, np.random.default_rng(0))
    goals = torch.cat(
        [features(goal_frames[i : i + 512], generator, train=False) for i in range(0, len(index), 512)]
    ).cpu()
    policy = IQLPolicy(trunk.cpu(), config.pca_dim, nn.Identity())  # d3rlpy's actor replaces it after fit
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
    d3rlpy.seed(settings.seed)
    algo = algo_config.create(device=algo_device)
    dataset = d3rlpy.dataset.MDPDataset(observations, actions, rewards, terminals)
    history = algo.fit(
        dataset,
        n_steps=config.steps,
        n_steps_per_epoch=min(config.steps_per_epoch, config.steps),
        show_progress=settings.progress,
        logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
    )
    policy.actor = algo.impl.modules.policy
    labelled, labels = run.gripper_frames, run.gripper_labels
    gripper_features = (
        torch.cat([features(labelled[i : i + 512], generator, False) for i in range(0, len(labelled), 512)]).cpu()
        if len(labelled)
        else torch.zeros(0, trunk.feature_dim)
    )
    metrics: dict[str, float] = {}
    run.write_record()
    with (run.dir / "metrics.jsonl").open("w") as handle:
        for epoch, values in history:
            line = {f"train/{k}": float(v) for k, v in values.items()} | {"epoch": int(epoch)}
            handle.write(json.dumps(line) + "\n")
            metrics = line
    metrics = {**metrics, **_fit_gripper(policy, gripper_features, labels, settings.seed)}
    metrics["train/reward_mean"] = float(rewards.mean())
    metrics["train/reward_goal_share"] = float((rewards == config.goal_reward).mean())
    info = {
        **run.model_info,
        "method": "iql",
        "pca_dim": int(policy.pca_basis.shape[1]),  # fewer than asked when there are fewer frames
        "observation_dim": int(observations.shape[1]),
        "d3rlpy_config": algo_config.serialize_to_dict(),
    }
    epochs = int(history[-1][0]) if history else 0
    checkpoint_config = {
        **run.record,
        "model": info,
        "epoch": epochs,
        "gripper_trained": bool(len(labels)),
        "metrics": metrics,
    }
    save_epoch(run.dir / "checkpoints", epochs, policy, run.candidates, checkpoint_config, None, 1, 1)
    seconds = time.perf_counter() - started
    return TrainResult(
        run.dir,
        run.dir / "checkpoints" / "last",
        config.steps,
        metrics,
        seconds,
        config.steps * config.batch_size / seconds,
    )
