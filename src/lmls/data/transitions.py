"""A dataset's transitions (i_t, a_t, i_{t+1}) with their goal ranges, the episode split, G's labelled frames.

Frames are named by their global index in the dataset (the row of the frame in
the data files), so images, decoded-frame caches and trunk-feature caches all
share one address. With a read-time stride k, a transition is frame t -> t + k.

- goal `last` (paper): i_g is the episode's last (sub-sampled) frame;
  goal `later` (the authors' code): a uniformly random later frame of the episode;
  goal `later-closed`: a uniformly random later frame whose gripper label is closed (the last
  frame where there is none).

`ViewNeighbours` finds, for every frame of some episodes, the frames of the other episodes whose camera
was nearest where it was taken with the gripper in the other state: the hard negative states of
`SamplerConfig.view_negatives`.
"""

from __future__ import annotations

import numpy as np

from lmls import geometry
from lmls.data import schema
from lmls.data.config import GoalMode
from lmls.data.dataset import EpisodeDataset
from lmls.errors import DatasetError

__all__ = ["TransitionIndex", "ViewNeighbours", "constant_label", "delayed_labels", "labelled_frames", "split_episodes"]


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
        self._closed: dict[int, np.ndarray] = {}  # episode -> positions of its closed-gripper frames
        for episode in np.asarray(episodes, dtype=int):
            length = ds.episode_length(int(episode))
            if length < 2:
                continue
            if schema.GRIPPER_KEY in ds.reader.features:
                self._closed[int(episode)] = np.flatnonzero(ds.gripper_labels(int(episode)) == 1)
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

    def episode_rows(self, rows: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
        """(len(rows), count) random transitions (rows of this index) of each of `rows`' own episode."""
        first = rows - (self.goal_first[rows] - 1)  # an episode's transitions are consecutive rows
        return first[:, None] + rng.integers(0, self.goal_last[rows][:, None], size=(len(rows), count))

    def goal_frames(self, rows: np.ndarray, mode: GoalMode, rng: np.random.Generator) -> np.ndarray:
        """Global frame indices of the goals of transitions `rows`."""
        last = self.goal_last[rows]
        if mode is GoalMode.LATER_CLOSED:
            position = last.copy()
            for k, row in enumerate(rows):
                closed = self._closed.get(int(self.episode[row]), np.zeros(0, np.int64))
                later = closed[closed >= self.goal_first[row]]
                if len(later):
                    position[k] = later[rng.integers(0, len(later))]
        else:
            position = last if mode is GoalMode.LAST else rng.integers(self.goal_first[rows], last + 1)
        base = np.array([self.episode_base[int(e)] for e in self.episode[rows]])
        return base + position * self.stride


def constant_label(labels: np.ndarray) -> int | None:
    """The label every one of `labels` (0 open, 1 closed) has, or None when they differ or there are none."""
    labels = np.asarray(labels)
    if not len(labels) or not (labels == labels[0]).all():
        return None
    return int(labels[0])


def delayed_labels(labels: np.ndarray, delay: int) -> np.ndarray:
    """An episode's gripper labels (stored frames) with every frame taking the label `delay` frames earlier; the
    first `delay` frames keep the first frame's."""
    labels = np.asarray(labels)
    if delay <= 0 or not len(labels):
        return labels
    shifted = np.empty_like(labels)
    head = min(delay, len(labels))
    shifted[:head] = labels[0]
    shifted[head:] = labels[: len(labels) - head]
    return shifted


def labelled_frames(
    ds: EpisodeDataset, episodes: np.ndarray, limit: int | None, seed: int, delay: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """(global frame indices, 0/1 labels) of the gripper-labelled frames of `episodes`, at most `limit`; with
    `delay`, each frame labelled as the stored frame that many before it (`delayed_labels`)."""
    frames, labels = [], []
    for episode in episodes:
        raw = int(ds.reader.from_index[episode]) + np.arange(ds.episode_length(int(episode))) * ds.stride
        if delay:
            stored = ds.reader.episode_column(int(episode), schema.GRIPPER_KEY).astype(np.int64)
            values = delayed_labels(stored, delay)[:: ds.stride]
        else:
            values = ds.gripper_labels(int(episode))
        keep = values >= 0
        frames.append(raw[keep])
        labels.append(values[keep])
    frames_arr, labels_arr = np.concatenate(frames), np.concatenate(labels)
    if limit is not None and limit < len(frames_arr):
        chosen = np.sort(np.random.default_rng([seed, 41]).choice(len(frames_arr), size=limit, replace=False))
        frames_arr, labels_arr = frames_arr[chosen], labels_arr[chosen]
    return frames_arr, labels_arr


class ViewNeighbours:
    """For each sub-sampled frame of `episodes`, the `count` frames of the other ones among them whose camera
    centre is nearest its own and whose gripper label is the other state (0 open against 1 closed).

    `frames` are the global indices of every sub-sampled frame of the episodes (ascending), `table` (len(frames),
    count) their neighbours' global indices, -1 where there are fewer (an unlabelled frame has none)."""

    def __init__(self, ds: EpisodeDataset, episodes: np.ndarray, count: int, block: int = 256) -> None:
        if count < 1:
            raise DatasetError(f"count must be >= 1, got {count}")
        frames, centres, labels, owners = [], [], [], []
        for episode in np.sort(np.asarray(episodes, dtype=int)):
            base = int(ds.reader.from_index[episode])
            frames.append(base + np.arange(ds.episode_length(int(episode))) * ds.stride)
            centres.append(ds.camera_poses(int(episode))[:, :3, 3])
            labels.append(ds.gripper_labels(int(episode)))
            owners.append(np.full(len(frames[-1]), episode))
        self.frames = np.concatenate(frames)
        centre, label, owner = np.concatenate(centres), np.concatenate(labels), np.concatenate(owners)
        if not ((label == 0).any() and (label == 1).any()):
            raise DatasetError(
                f"{ds.root}: view negatives need frames with the gripper open and closed; these episodes' labels "
                f"are {sorted(set(label.tolist()))} (1 closed, 0 open, -1 unlabelled)"
            )
        self.table = np.full((len(self.frames), count), -1, dtype=np.int64)
        for start in range(0, len(self.frames), block):
            part = slice(start, start + block)
            distance = ((centre[part, None, :] - centre[None, :, :]) ** 2).sum(-1)
            allowed = (label[part, None] >= 0) & (label[None, :] >= 0) & (label[part, None] != label[None, :])
            allowed &= owner[part, None] != owner[None, :]
            distance[~allowed] = np.inf
            nearest = np.argsort(distance, axis=1, kind="stable")[:, :count]
            found = np.take_along_axis(distance, nearest, axis=1) < np.inf
            self.table[part] = np.where(found, self.frames[nearest], -1)

    def draw(self, goals: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
        """(len(goals), count) global frame indices: random neighbours (with replacement) of each goal frame, -1
        where a goal has none."""
        rows = np.searchsorted(self.frames, goals)
        if np.any(rows >= len(self.frames)) or np.any(self.frames[np.minimum(rows, len(self.frames) - 1)] != goals):
            raise DatasetError("a goal frame is not one of the view neighbours' frames")
        available = (self.table[rows] >= 0).sum(1)
        picks = (rng.random((len(goals), count)) * np.maximum(available, 1)[:, None]).astype(np.int64)
        drawn = np.take_along_axis(self.table[rows], picks, axis=1)
        drawn[available == 0] = -1
        return drawn
