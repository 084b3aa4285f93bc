"""LMLS's training minibatches: transitions with their goals and the negative actions of InfoNCE.

- negatives `dataset` (paper): M actions drawn uniformly from the training actions
  for every sample; the positive is the true action at logit 0.
  negatives `pool` (the authors' code): one fixed pool of P training actions; the
  positive is the pool member nearest the true action, all others are negatives.
  `episode_negatives` K replaces K of each sample's M dataset negatives with actions of
  its own episode. `view_negatives` V adds V real frames per sample as negative states
  (`Batch.view_negatives`, `lmls.data.transitions.ViewNeighbours`): frames of other episodes
  taken from nearest where the goal frame was, with the gripper in the other state.
  The validation batch keeps dataset negatives without view negatives, so the validation
  loss (and the best checkpoint) is measured the same way whatever K and V.

`TransitionSampler` has `state_dict`/`load_state_dict`, so an interrupted run
resumes mid-epoch with the very batches it would have drawn.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from lmls.data.config import GoalMode
from lmls.data.transitions import TransitionIndex, ViewNeighbours
from lmls.errors import ConfigError
from lmls.training.config import NegativeMode, SamplerConfig

__all__ = ["Batch", "TransitionSampler"]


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
    view_negatives: np.ndarray | None = None
    """(B, V) global indices of negative frames, -1 where a sample's goal has none (`view_negatives`)."""


class TransitionSampler:
    """Shuffled minibatches over a TransitionIndex, epoch after epoch, resumable."""

    VIEW_POOL = 8
    """View negatives are drawn from each goal frame's this many nearest frames in the other gripper state."""

    def __init__(
        self,
        index: TransitionIndex,
        config: SamplerConfig,
        goal: GoalMode,
        batch_size: int,
        seed: int,
        views: ViewNeighbours | None = None,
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
        if config.view_negatives and views is None:
            raise ConfigError("view_negatives needs the training episodes' ViewNeighbours")
        self.views = views if config.view_negatives else None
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
            if self.config.episode_negatives:  # drawn only when asked, so other runs keep their batches
                own = self.index.episode_rows(rows, self.config.episode_negatives, self.rng)
                negatives[:, : self.config.episode_negatives] = self.index.actions[own]
        else:
            labels = self.pool_labels(actions)
        goals = self.index.goal_frames(rows, self.goal, self.rng)
        views = None if self.views is None else self.views.draw(goals, self.config.view_negatives, self.rng)
        return Batch(self.index.frame[rows], self.index.next_frame[rows], goals, actions, negatives, labels, views)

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
