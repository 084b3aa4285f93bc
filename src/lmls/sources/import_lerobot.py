"""Import an existing LeRobot v3 dataset: one camera and the columns holding its pose.

The pose may be stored as position + quaternion (either order) or as a 12/16-value
row-major matrix, anywhere inside a vector feature (--pose-offset), in metres or
scaled (--position-scale 0.001 for millimetres). A gripper column, if named, is
thresholded into open/closed labels. Actions are recomputed from the poses.
"""

from __future__ import annotations

import enum
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from lmls import geometry
from lmls.data import schema
from lmls.data.episode import Episode
from lmls.data.lerobot_reader import LeRobotReader
from lmls.errors import GeometryError, SourceError
from lmls.sources.import_common import OutputConfig, write_episodes

__all__ = ["CONFIG", "ImportLeRobotConfig", "PoseLayout", "decode_pose_rows", "run"]


class PoseLayout(str, enum.Enum):
    """How a pose is laid out in a vector feature."""

    XYZ_XYZW = "xyz_xyzw"
    """x, y, z, then the quaternion scalar-last (7 values)."""
    XYZ_WXYZ = "xyz_wxyz"
    """x, y, z, then the quaternion scalar-first (7 values)."""
    MATRIX12 = "matrix12"
    """The first three rows of the 4x4 matrix, row-major (12 values)."""
    MATRIX16 = "matrix16"
    """The whole 4x4 matrix, row-major (16 values)."""

    @property
    def width(self) -> int:
        return {"xyz_xyzw": 7, "xyz_wxyz": 7, "matrix12": 12, "matrix16": 16}[self.value]


@dataclass
class ImportLeRobotConfig:
    """Import a LeRobot v3 dataset that records a camera's pose."""

    source: Annotated[Path, tyro.conf.Positional]
    """LeRobot v3 dataset folder (meta/, data/, videos/)."""
    camera: str | None = None
    """Video feature to import, e.g. observation.images.wrist (None: the first camera)."""
    pose_key: str = "observation.state"
    """Per-frame feature holding the camera pose."""
    pose_offset: int = 0
    """Index inside pose_key where the pose starts."""
    pose_layout: PoseLayout = PoseLayout.XYZ_XYZW
    """How the pose is laid out. A quaternion whose norm is within 1% of 1 is normalised; one further off is an
    error naming its frame."""
    pose_convention: geometry.CameraConvention = geometry.CameraConvention.OPENCV
    """Axis convention of the camera pose; opengl (y up, looking along -z) is converted."""
    position_scale: float = 1.0
    """Multiplies positions to get metres (0.001 for millimetres)."""
    gripper_key: str | None = None
    """Per-frame feature with the gripper state or command (None: no labels)."""
    gripper_index: int = 0
    """Index inside gripper_key."""
    gripper_threshold: float = 0.5
    """Values above this are 'closed' (below, with --gripper-closed-below)."""
    gripper_closed_below: bool = False
    """Treat values below the threshold as closed (e.g. a finger opening width)."""
    episodes: list[int] | None = None
    """Episode indices to import (None: all)."""
    output: OutputConfig = field(default_factory=lambda: OutputConfig(out=Path("runs/from-lerobot")))
    """Output dataset."""


def decode_pose_rows(rows: np.ndarray, layout: PoseLayout, position_scale: float = 1.0) -> np.ndarray:
    """(T, width) pose values -> (T, 4, 4) poses; raises GeometryError on non-rigid ones."""
    rows = np.asarray(rows, dtype=np.float64)
    if layout in (PoseLayout.XYZ_XYZW, PoseLayout.XYZ_WXYZ):
        order = "xyzw" if layout is PoseLayout.XYZ_XYZW else "wxyz"
        geometry.check_unit_quaternions(rows[:, 3:7], "frame", first=0)
        return geometry.pose_from_position_quat(rows[:, :3] * position_scale, rows[:, 3:7], order)
    matrices = geometry.identity((len(rows),))
    matrices[:, :3, :] = rows[:, :12].reshape(-1, 3, 4)
    if layout is PoseLayout.MATRIX16:
        matrices = rows[:, :16].reshape(-1, 4, 4).copy()
    matrices[:, :3, 3] *= position_scale
    return geometry.check_se3(matrices, what="pose")


def _episode(reader: LeRobotReader, episode: int, config: ImportLeRobotConfig, camera: str) -> Episode:
    feature = reader.features.get(config.pose_key)
    if feature is None:
        raise SourceError(
            f"{reader.root}: no feature {config.pose_key!r}; available: "
            f"{', '.join(k for k, f in reader.features.items() if f.get('dtype') != 'video')}"
        )
    values = reader.episode_column(episode, config.pose_key).reshape(int(reader.lengths[episode]), -1)
    end = config.pose_offset + config.pose_layout.width
    if values.shape[1] < end:
        raise SourceError(
            f"{reader.root}: {config.pose_key} has {values.shape[1]} values per frame; a "
            f"{config.pose_layout.value} pose at offset {config.pose_offset} needs {end}"
        )
    try:
        poses = decode_pose_rows(values[:, config.pose_offset : end], config.pose_layout, config.position_scale)
    except GeometryError as err:
        raise SourceError(f"{reader.root}: episode {episode}, {config.pose_key}: {err}") from None
    labels = None
    if config.gripper_key is not None:
        grip = reader.episode_column(episode, config.gripper_key).reshape(len(poses), -1)[:, config.gripper_index]
        closed = grip < config.gripper_threshold if config.gripper_closed_below else grip > config.gripper_threshold
        labels = closed.astype(np.int64)
    return Episode(
        images={schema.camera_name(camera): reader.episode_frames(episode, camera)},
        camera_poses=geometry.to_opencv_camera(poses, config.pose_convention),
        task=reader.episode_task(episode),
        gripper_labels=labels,
        info={"name": f"{reader.root.name}-{episode}", "source": str(reader.root), "source_episode": episode},
    )


def run(config: ImportLeRobotConfig) -> None:
    reader = LeRobotReader(config.source)
    camera = config.camera or (reader.video_keys[0] if reader.video_keys else None)
    if camera is None or camera not in reader.video_keys:
        raise SourceError(f"{config.source}: no camera {camera!r}; available: {', '.join(reader.video_keys) or 'none'}")
    selected = config.episodes if config.episodes is not None else list(range(reader.num_episodes))
    for episode in selected:
        reader.episode_slice(episode)

    def episodes() -> Iterator[Episode]:
        for episode in selected:
            yield _episode(reader, episode, config, camera)

    root, count, frames = write_episodes(
        episodes(),
        reader.fps,
        config.output,
        "import lerobot",
        config,
        {"kind": "lerobot", "inputs": str(config.source), "camera": camera},
    )
    reader.close()
    print(f"imported {count} episodes ({frames} frames) -> {root}")


CONFIG = ImportLeRobotConfig
