"""Episodes of an lmls dataset: images, camera poses, actions, gripper labels, goals.

    ds = EpisodeDataset("runs/push", stride=5)   # every 5th frame, as the authors' code
    ds.image(3, 0)                 # (H, W, 3) uint8 RGB: episode 3, (sub-sampled) frame 0
    ds.camera_poses(3)             # (T, 4, 4) transform_camera_to_world
    ds.actions(3, "translation")   # (T - 1, 3): P_t^-1 P_{t+1} of the sub-sampled frames
    ds.goal_image(3)               # the episode's goal image I_g

Frame sub-sampling is a read-time option: with stride k, the frames are
0, k, 2k, ... and the actions are the relative transforms between them,
recomputed from the poses. The stored `action` column is checked against the
poses on open, so a dataset whose actions disagree with its poses is refused.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lmls import geometry
from lmls.data import schema
from lmls.data.decoded_frames import FrameCache
from lmls.data.lerobot_reader import LeRobotReader
from lmls.errors import DatasetError

__all__ = ["EpisodeDataset"]

_ACTION_ATOL = 1e-4
"""How far (per entry) a stored action may be from the one its poses give."""


class EpisodeDataset:
    """Read access to an lmls dataset (LeRobot v3 layout with camera poses)."""

    def __init__(
        self,
        root: Path | str,
        stride: int = 1,
        camera: str | None = None,
        frame_cache: bool = False,
        cache_dir: Path | None = None,
        check_actions: bool = True,
        progress: bool = True,
    ) -> None:
        if stride < 1:
            raise DatasetError(f"stride must be >= 1, got {stride}")
        self.reader = LeRobotReader(Path(root))
        self.root = self.reader.root
        self.stride = stride
        missing = [k for k in (schema.POSE_KEY, schema.ACTION_KEY) if k not in self.reader.features]
        if missing:
            raise DatasetError(
                f"{self.root}: not an lmls dataset (no {', '.join(missing)} feature); "
                "import LeRobot datasets with `lmls import lerobot`"
            )
        if not self.reader.video_keys:
            raise DatasetError(f"{self.root}: has no camera (video) features")
        section = self.reader.lmls_section()
        self.camera_key = schema.camera_key(camera) if camera else section.get("pose_camera", self.reader.video_keys[0])
        if self.camera_key not in self.reader.video_keys:
            raise DatasetError(
                f"{self.root}: no camera {camera!r}; available: "
                f"{', '.join(schema.camera_name(k) for k in self.reader.video_keys)}"
            )
        self._poses = self._load_poses()
        if check_actions:
            self._check_actions()
        self._cache: FrameCache | None = None
        if frame_cache:
            self.use_frame_cache(cache_dir, progress)

    def use_frame_cache(self, cache_dir: Path | None = None, progress: bool = True) -> None:
        """Decodes every frame of the camera once into the shared frame cache (or reuses it) and reads frames
        from there from now on."""
        self._cache = FrameCache(self.reader, self.camera_key, cache_dir, progress=progress)

    # --- loading and checks ----------------------------------------------------------------

    def _load_poses(self) -> np.ndarray:
        rows = self.reader.column(schema.POSE_KEY).astype(np.float64)
        if rows.shape[1] != 7:
            raise DatasetError(f"{self.root}: {schema.POSE_KEY} must have 7 values per frame, got {rows.shape[1]}")
        bad = np.flatnonzero(~np.isfinite(rows).all(axis=1) | (np.linalg.norm(rows[:, 3:], axis=1) < 1e-6))
        if bad.size:
            episode = int(np.searchsorted(self.reader.from_index, bad[0], side="right") - 1)
            raise DatasetError(
                f"{self.root}: {schema.POSE_KEY} of frame {bad[0] - self.reader.from_index[episode]} "
                f"of episode {episode} is NaN or not a rotation"
            )
        return geometry.pose_from_position_quat(rows[:, :3], rows[:, 3:], "xyzw")

    def _check_actions(self) -> None:
        stored = self.reader.column(schema.ACTION_KEY).astype(np.float64)
        expected = np.empty_like(stored)
        for episode in range(self.num_episodes):
            rows = self.reader.episode_slice(episode)
            poses = self._poses[rows]
            motions = np.concatenate([geometry.relative_transforms(poses), geometry.identity((1,))])
            expected[rows] = geometry.encode_action(motions, "matrix")
        worst = np.abs(stored - expected).max(axis=1)
        if worst.max(initial=0.0) > _ACTION_ATOL:
            frame = int(np.argmax(worst))
            raise DatasetError(
                f"{self.root}: the stored action of frame index {frame} disagrees with the camera "
                f"poses by {worst[frame]:.3g}; rewrite the dataset with lmls"
            )

    # --- sizes -----------------------------------------------------------------------------

    @property
    def num_episodes(self) -> int:
        return self.reader.num_episodes

    @property
    def fps(self) -> float:
        """Frames per second after sub-sampling."""
        return self.reader.fps / self.stride

    @property
    def image_shape(self) -> tuple[int, int, int]:
        return tuple(self.reader.features[self.camera_key]["shape"])  # type: ignore[return-value]

    def _raw_length(self, episode: int) -> int:
        self.reader.episode_slice(episode)  # range check
        return int(self.reader.lengths[episode])

    def episode_length(self, episode: int) -> int:
        """Frames of `episode` after sub-sampling."""
        return (self._raw_length(episode) - 1) // self.stride + 1

    @property
    def lengths(self) -> np.ndarray:
        return (self.reader.lengths - 1) // self.stride + 1

    @property
    def num_frames(self) -> int:
        return int(self.lengths.sum())

    def raw_frame(self, episode: int, frame: int) -> int:
        """The stored frame index of sub-sampled frame `frame`."""
        length = self.episode_length(episode)
        if not -length <= frame < length:
            raise DatasetError(f"{self.root}: frame {frame} is outside episode {episode} (length {length})")
        return (frame % length) * self.stride

    # --- per-frame data --------------------------------------------------------------------

    def camera_poses(self, episode: int) -> np.ndarray:
        """(T, 4, 4) transform_camera_to_world of the sub-sampled frames (OpenCV convention)."""
        return self._poses[self.reader.episode_slice(episode)][:: self.stride].copy()

    def motions(self, episode: int) -> np.ndarray:
        """(T - 1, 4, 4) relative transforms P_t^-1 P_{t+1} between sub-sampled frames."""
        return geometry.relative_transforms(self.camera_poses(episode))

    def actions(self, episode: int, encoding: geometry.ActionEncoding | str = "translation") -> np.ndarray:
        """(T - 1, action_dim) actions of `episode` in `encoding` (direction: unit vectors)."""
        return geometry.encode_action(self.motions(episode), encoding)

    def step_sizes(self, episode: int) -> np.ndarray:
        """(T - 1,) translation length of each action, metres."""
        return np.linalg.norm(self.motions(episode)[:, :3, 3], axis=-1)

    def all_actions(self, encoding: geometry.ActionEncoding | str = "translation") -> np.ndarray:
        """Actions of every episode, stacked: (sum(T - 1), action_dim)."""
        return np.concatenate([self.actions(e, encoding) for e in range(self.num_episodes)])

    def feature(self, episode: int, key: str) -> np.ndarray:
        """Any per-frame feature of the sub-sampled frames, e.g. "observation.environment_state"."""
        return self.reader.episode_column(episode, key)[:: self.stride]

    def gripper_labels(self, episode: int) -> np.ndarray:
        """(T,) int: 1 closed, 0 open, -1 unlabelled."""
        return self.feature(episode, schema.GRIPPER_KEY).astype(np.int64)

    def task(self, episode: int) -> str:
        return self.reader.episode_task(episode)

    def success(self, episode: int) -> bool | None:
        values = self.reader.episodes.get(schema.EPISODE_SUCCESS_KEY)
        return None if values is None else values[episode]

    def episode_info(self, episode: int) -> dict:
        return self.reader.episode_info(episode, schema.EPISODE_INFO_KEY)

    # --- images ----------------------------------------------------------------------------

    def image(self, episode: int, frame: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of sub-sampled frame `frame` of `episode` (negative counts from the end)."""
        raw = self.raw_frame(episode, frame)
        if self._cache is not None:
            return self._cache[int(self.reader.from_index[episode]) + raw]
        return self.reader.frame(episode, raw, self.camera_key)

    def images(self, episode: int) -> np.ndarray:
        """(T, H, W, 3) uint8 RGB of all sub-sampled frames of `episode`."""
        if self._cache is not None:
            rows = self.reader.episode_slice(episode)
            return np.asarray(self._cache.frames[rows][:: self.stride])
        return self.reader.episode_frames(episode, self.camera_key)[:: self.stride]

    def image_at(self, index: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of the frame with global index `index` (its row in the data files)."""
        if self._cache is not None:
            return self._cache[int(index)]
        episode = int(np.searchsorted(self.reader.from_index, index, side="right") - 1)
        return self.reader.frame(episode, int(index - self.reader.from_index[episode]), self.camera_key)

    def goal_frame(self, episode: int) -> int:
        """Stored frame index of the episode's goal image (its last frame unless the source said otherwise)."""
        values = self.reader.episodes.get(schema.EPISODE_GOAL_KEY)
        if values is None or values[episode] is None:
            return self._raw_length(episode) - 1
        return int(values[episode])

    def goal_image(self, episode: int) -> np.ndarray:
        """The goal image I_g of `episode`, (H, W, 3) uint8 RGB."""
        raw = self.goal_frame(episode)
        if self._cache is not None:
            return self._cache[int(self.reader.from_index[episode]) + raw]
        return self.reader.frame(episode, raw, self.camera_key)

    def close(self) -> None:
        self.reader.close()

    def __enter__(self) -> EpisodeDataset:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"EpisodeDataset({str(self.root)!r}, episodes={self.num_episodes}, frames={self.num_frames}, "
            f"stride={self.stride}, camera={schema.camera_name(self.camera_key)!r})"
        )
