"""Rerun views (rerun-sdk): a dataset's episodes as an .rrd file the Rerun viewer opens (`rerun FILE.rrd`).

Entities, on the `frame` timeline (each episode's frame index, so episodes play side by side):
- `world/episode_NNN/camera`: the camera's pose (OpenCV axes: x right, y down, z forward) with a pinhole frustum
  and the frame it saw, so the images sit at their poses in the 3-D view;
- `world/episode_NNN/trajectory`: the whole camera path (static), one colour per episode;
- `world/episode_NNN/action`: the action as an arrow from the camera to where the next frame's camera is;
- `episode_NNN/gripper_closed`: the gripper label (1 closed, 0 open, -1 unlabelled).

`lmls.evaluation.rerun_rollouts` adds an evaluation's rollouts with the same layout. Images are stored as JPEG
(quality 90) to keep a 100-episode file small; poses and labels are exact.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lmls.atomic import replaced
from lmls.errors import LmlsError

if TYPE_CHECKING:
    from lmls.data.dataset import EpisodeDataset

__all__ = [
    "DEFAULT_FOV_DEG",
    "JPEG_QUALITY",
    "check_rerun",
    "episode_colour",
    "log_camera",
    "log_dataset",
    "recording",
    "rerun_sdk",
]

APPLICATION = "lmls"
DEFAULT_FOV_DEG = 90.0
"""Vertical field of view drawn for a camera whose dataset does not record one (Meta-World's wrist camera's)."""
JPEG_QUALITY = 90


def rerun_sdk() -> Any:
    """The rerun module; an LmlsError naming the extra that installs it when it is missing."""
    try:
        import rerun
    except ImportError as err:
        raise LmlsError(f"--rerun needs rerun-sdk ({err}): pip install 'lmls[rerun]'") from None
    return rerun


def check_rerun() -> None:
    """Refuses --rerun at once, before any work, where rerun-sdk is not installed."""
    rerun_sdk()


@contextmanager
def recording(path: Path, recording_id: str) -> Iterator[Any]:
    """A Rerun recording stream that writes `path` whole when the block ends (nothing on an error)."""
    rr = rerun_sdk()

    with replaced(Path(path)) as partial:
        stream = rr.RecordingStream(APPLICATION, recording_id=recording_id)
        stream.save(partial)
        stream.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # Meta-World's and most robots' world
        try:
            yield stream
        finally:
            stream.flush()
            stream.disconnect()


def episode_colour(episode: int, count: int) -> list[int]:
    """An RGB colour for episode `episode` of `count`, from matplotlib's viridis."""
    from matplotlib import colormaps

    rgba = colormaps["viridis"](episode / max(count - 1, 1))
    return [int(255 * c) for c in rgba[:3]]


def log_camera(stream: Any, entity: str, pose: np.ndarray, image: np.ndarray, fov_deg: float) -> None:
    """The camera at `pose` ((4, 4) camera-to-world, OpenCV axes) with its frustum and the image it saw."""
    rr = rerun_sdk()

    height, width = image.shape[:2]
    focal = 0.5 * height / np.tan(np.radians(fov_deg) / 2)
    stream.log(entity, rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
    stream.log(
        f"{entity}/image",
        rr.Pinhole(focal_length=float(focal), width=width, height=height, camera_xyz=rr.ViewCoordinates.RDF),
    )
    stream.log(f"{entity}/image", rr.Image(np.ascontiguousarray(image)).compress(jpeg_quality=JPEG_QUALITY))


def _fov(ds: EpisodeDataset) -> float:
    camera = ds.reader.info.get("lmls", {}).get("source", {}).get("camera", {})
    return float(camera.get("fov", DEFAULT_FOV_DEG)) if isinstance(camera, dict) else DEFAULT_FOV_DEG


def log_dataset(ds: EpisodeDataset, path: Path) -> Path:
    """Writes every episode of `ds` (at its stride) to the .rrd file `path`; returns it."""
    rr = rerun_sdk()

    fov = _fov(ds)
    with recording(path, recording_id=f"dataset-{ds.root.name}") as stream:
        for episode in range(ds.num_episodes):
            name = f"episode_{episode:03d}"
            poses = ds.camera_poses(episode)
            labels = ds.gripper_labels(episode)
            images = ds.images(episode)
            colour = episode_colour(episode, ds.num_episodes)
            stream.log(f"world/{name}/trajectory", rr.LineStrips3D([poses[:, :3, 3]], colors=[colour]), static=True)
            for t in range(len(poses)):
                stream.set_time("frame", sequence=t)
                log_camera(stream, f"world/{name}/camera", poses[t], images[t], fov)
                if t + 1 < len(poses):
                    step = poses[t + 1, :3, 3] - poses[t, :3, 3]
                    stream.log(f"world/{name}/action", rr.Arrows3D(origins=[poses[t, :3, 3]], vectors=[step]))
                stream.log(f"{name}/gripper_closed", rr.Scalars(float(labels[t])))
    return Path(path)
