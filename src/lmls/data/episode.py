"""One demonstration in memory: frames, camera poses, gripper labels, extras.

Every source (simulator, importers) produces `Episode`s and hands them to the
dataset writer. Actions are not part of an episode: the writer derives them from
the camera poses through `lmls.geometry`, so they can never disagree.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lmls import geometry
from lmls.errors import DatasetError

__all__ = ["GRIPPER_CLOSED", "GRIPPER_OPEN", "GRIPPER_UNLABELLED", "Episode"]

GRIPPER_OPEN = 0
GRIPPER_CLOSED = 1
GRIPPER_UNLABELLED = -1
"""Gripper labels per frame: the commanded state (0 open, 1 closed) or -1 where unknown."""


@dataclass
class Episode:
    """A demonstration of T frames."""

    images: dict[str, np.ndarray]
    """Camera name -> (T, H, W, 3) uint8 RGB frames. The first camera is the posed one."""
    camera_poses: np.ndarray
    """(T, 4, 4) transform_camera_to_world of the first camera, OpenCV convention."""
    task: str
    """What the demonstration does, in words (LeRobot's task string)."""
    gripper_labels: np.ndarray | None = None
    """(T,) int: 1 closed, 0 open, -1 unlabelled; None means all unlabelled."""
    timestamps: np.ndarray | None = None
    """(T,) seconds from the episode's start; None means frame_index / fps."""
    success: bool | None = None
    """Whether the demonstration achieved the task (None: unknown)."""
    goal_frame_index: int | None = None
    """Frame whose image is the goal image I_g (None: the last frame, as in the paper)."""
    extras: dict[str, np.ndarray] = field(default_factory=dict)
    """Additional per-frame float32 features, name -> (T, ...), e.g. the simulator state."""
    info: dict[str, object] = field(default_factory=dict)
    """JSON-serialisable facts about the episode (seed, source files, ...)."""

    @property
    def length(self) -> int:
        return int(self.camera_poses.shape[0])

    def validate(self, where: str = "episode") -> None:
        """Raises DatasetError naming `where` and the field if anything is inconsistent."""
        t = self.length
        if t < 2:
            raise DatasetError(f"{where}: an episode needs at least 2 frames, got {t}")
        if self.camera_poses.shape != (t, 4, 4):
            raise DatasetError(f"{where}: camera_poses must be (T, 4, 4), got {self.camera_poses.shape}")
        bad = [k for k in range(t) if not geometry.is_se3(self.camera_poses[k], atol=1e-4)]
        if bad:
            try:
                geometry.check_se3(self.camera_poses[bad[0]], atol=1e-4)
            except geometry.GeometryError as err:
                raise DatasetError(f"{where}: camera pose of frame {bad[0]}: {err}") from None
        if not self.images:
            raise DatasetError(f"{where}: an episode needs at least one camera")
        for name, frames in self.images.items():
            if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
                raise DatasetError(
                    f"{where}: images[{name!r}] must be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}"
                )
            if frames.shape[0] != t:
                raise DatasetError(
                    f"{where}: {frames.shape[0]} frames from camera {name!r} but "
                    f"{t} camera poses (inconsistent lengths)"
                )
        per_frame = {"gripper_labels": self.gripper_labels, "timestamps": self.timestamps, **self.extras}
        for name, values in per_frame.items():
            if values is not None and len(values) != t:
                raise DatasetError(
                    f"{where}: {name} has {len(values)} entries but there are {t} frames (inconsistent lengths)"
                )
        if self.gripper_labels is not None and not np.isin(self.gripper_labels, (-1, 0, 1)).all():
            raise DatasetError(f"{where}: gripper_labels must be -1, 0 or 1")
        if self.timestamps is not None and (
            np.any(~np.isfinite(self.timestamps)) or np.any(np.diff(self.timestamps) <= 0)
        ):
            raise DatasetError(f"{where}: timestamps must be finite and strictly increasing")
        if self.goal_frame_index is not None and not 0 <= self.goal_frame_index < t:
            raise DatasetError(f"{where}: goal_frame_index {self.goal_frame_index} is outside [0, {t})")
