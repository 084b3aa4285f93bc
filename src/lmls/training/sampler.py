"""Training tuples (i_t, a_t, i_{t+1}, i_g) and the negative actions of InfoNCE.

Frames are named by their global index in the dataset (the row of the frame in
the data files), so images, decoded-frame caches and trunk-feature caches all
share one address. With a read-time stride k, a transition is frame t -> t + k.

- goal `last` (paper): i_g is the episode's last (sub-sampled) frame;
  goal `later` (the authors' code): a uniformly random later frame of the episode.
- negatives `dataset` (paper): M actions drawn uniformly from the training actions
  for every sample; the positive is the true action at logit 0.
  negatives `pool` (the authors' code): one fixed pool of P training actions; the
  positive is the pool member nearest the true action, all others are negatives.

`TransitionSampler` has `state_dict`/`load_state_dict`, so an interrupted run
resumes mid-epoch with the very batches it would have drawn.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from lmls import geometry
from lmls.data.dataset import EpisodeDataset
from lmls.errors import ConfigError, DatasetError
from lmls.training.config import GoalMode, NegativeMode, SamplerConfig

__all__ = [
    "Batch",
    "TransitionIndex",
    "TransitionSampler",
    "labelled_frames",
    "split_episodes",
]


def split_episodes(num_episodes: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) episode indices; at least one of each when val_fraction > 0 and there are >= 2 episodes."""
    if num_episodes < 1:
        raise DatasetError("the dataset has no episodes")
    order = np.random.default_rng([seed, 17]).permutation(num_episodes)
    wanted = round(val_fraction * num_episodes)
    n_val = min(max(wanted, 1), num_episodes - 1) if val_fraction > 0 and num_episodes >= 2 else 0
    return np.sort(order[n_val:]), np.sort(order[:n_val])


class TransitionIndex:
    """Every transition of some episodes: frame addresses, actions, goal ranges."""

    def __init__(self, ds: EpisodeDataset, episodes: np.ndarray, encoding: geometry.ActionEncoding | str) -> None:
        self.encoding = geometry.ActionEncoding.parse(encoding)
        frames, nexts, goal_first, goal_last, actions, owners = [], [], [], [], [], []
        for episode in np.asarray(episodes, dtype=int):
            length = ds.episode_length(int(episode))
            if length < 2:
                continue
            base = int(ds.reader.from_index[episode])
            raw = base + np.arange(length) * ds.stride  # global indices of the sub-sampled frames
            frames.append(raw[:-1])
            nexts.append(raw[1:])
            goal_first.append(np.arange(1, length))  # positions, for `later` goals
            goal_last.append(np.full(length - 1, length - 1))
            actions.append(ds.actions(int(episode), self.encoding))
            owners.append(np.full(length - 1, episode))
        if not frames:
            raise DatasetError(f"{ds.root}: no episode has two frames (after stride {ds.stride}); nothing to train on")
        self.stride = ds.stride
        self.frame = np.concatenate(frames)
        self.next_frame = np.concatenate(nexts)
        self.episode = np.concatenate(owners)
        self.goal_first = np.concatenate(goal_first)
        self.goal_last = np.concatenate(goal_last)
        self.actions = np.concatenate(actions).astype(np.float32)
        self.episode_base = {int(e): int(ds.reader.from_index[e]) for e in np.unique(self.episode)}

    def __len__(self) -> int:
        return len(self.frame)

    def goal_frames(self, rows: np.ndarray, mode: GoalMode, rng: np.random.Generator) -> np.ndarray:
        """Global frame indices of the goals of transitions `rows`."""
        last = self.goal_last[rows]
        position = last if mode is GoalMode.LAST else rng.integers(self.goal_first[rows], last + 1)
        base = np.array([self.episode_base[int(e)] for e in self.episode[rows]])
        return base + position * self.stride


@dataclass
class Batch:
    """One minibatch, as frame addresses and actions (numpy)."""

    frames: np.ndarray
    """(B,) global index of I_t."""
    next_frames: np.ndarray
    """(B,) global index of I_{t+1}."""
    goal_frames: np.ndarray
    """(B,) global index of I_g."""
    actions: np.ndarray
    """(B, |a|) the true actions a_t."""
    negatives: np.ndarray | None
    """(B, M, |a|) negative actions (dataset mode), or (M, |a|) shared by the batch (shared_negatives)."""
    pool_labels: np.ndarray | None
    """(B,) index of the pool member nearest a_t (pool mode)."""


class TransitionSampler:
    """Shuffled minibatches over a TransitionIndex, epoch after epoch, resumable."""

    def __init__(
        self, index: TransitionIndex, config: SamplerConfig, goal: GoalMode, batch_size: int, seed: int
    ) -> None:
        if batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {batch_size}")
        self.index = index
        self.config = config
        self.goal = GoalMode(goal)
        self.batch_size = batch_size
        self.rng = np.random.default_rng([seed, 29])
        self.epoch = 0
        self.position = 0
        self._order = self.rng.permutation(len(index))
        self.pool = None
        if config.negative_mode is NegativeMode.POOL:
            pool_rng = np.random.default_rng([seed, 31])
            rows = pool_rng.choice(len(index), size=min(config.negatives, len(index)), replace=False)
            self.pool = index.actions[rows].copy()

    @property
    def batches_per_epoch(self) -> int:
        return int(np.ceil(len(self.index) / self.batch_size))

    def pool_labels(self, actions: np.ndarray) -> np.ndarray:
        """Index of the pool member nearest each action (Euclidean)."""
        assert self.pool is not None
        distances = ((actions[:, None, :] - self.pool[None, :, :]) ** 2).sum(-1)
        return distances.argmin(1)

    def _start_epoch(self) -> None:
        self.epoch += 1
        self.position = 0
        self._order = self.rng.permutation(len(self.index))

    def next_batch(self) -> Batch:
        """The next minibatch; a new epoch (fresh shuffle) starts after the last one."""
        if self.position >= len(self._order):
            self._start_epoch()
        rows = self._order[self.position : self.position + self.batch_size]
        self.position += len(rows)
        actions = self.index.actions[rows]
        negatives = labels = None
        if self.pool is None:
            shape = (self.config.negatives,) if self.config.shared_negatives else (len(rows), self.config.negatives)
            negatives = self.index.actions[self.rng.integers(0, len(self.index), size=shape)]
        else:
            labels = self.pool_labels(actions)
        return Batch(
            self.index.frame[rows],
            self.index.next_frame[rows],
            self.index.goal_frames(rows, self.goal, self.rng),
            actions,
            negatives,
            labels,
        )

    def epoch_batches(self) -> Iterator[Batch]:
        """The batches up to the end of the current epoch (after a resume: the remaining ones)."""
        if self.position >= len(self._order):
            self._start_epoch()
        while self.position < len(self._order):
            yield self.next_batch()

    def state_dict(self) -> dict[str, object]:
        return {
            "rng": self.rng.bit_generator.state,
            "epoch": self.epoch,
            "position": self.position,
            "order": self._order.tolist(),
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        self.rng.bit_generator.state = state["rng"]
        self.epoch = int(state["epoch"])
        self.position = int(state["position"])
        self._order = np.asarray(state["order"], dtype=np.int64)


def labelled_frames(
    ds: EpisodeDataset, episodes: np.ndarray, limit: int | None, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """(global frame indices, 0/1 labels) of the gripper-labelled frames of `episodes`, at most `limit`."""
    frames, labels = [], []
    for episode in episodes:
        raw = int(ds.reader.from_index[episode]) + np.arange(ds.episode_length(int(episode))) * ds.stride
        values = ds.gripper_labels(int(episode))
        keep = values >= 0
        frames.append(raw[keep])
        labels.append(values[keep])
    frames_arr, labels_arr = np.concatenate(frames), np.concatenate(labels)
    if limit is not None and limit < len(frames_arr):
        chosen = np.sort(np.random.default_rng([seed, 41]).choice(len(frames_arr), size=limit, replace=False))
        frames_arr, labels_arr = frames_arr[chosen], labels_arr[chosen]
    return frames_arr, labels_arr
