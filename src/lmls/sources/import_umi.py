"""Import a Universal Manipulation Interface (UMI) dataset: its replay buffer, a zarr v2 store in a zip or a folder.

UMI (Chi et al., RSS 2024) records a hand-held gripper with a GoPro and SLAM poses, the paper's setting. Its
replay buffer holds, in `data/`, `camera<k>_rgb` (T x H x W x 3 uint8, one JPEG-XL image per chunk through
imagecodecs' numcodecs codec), `robot<k>_eef_pos` and `robot<k>_eef_rot_axis_angle` (the gripper tip's pose,
metres and an axis-angle in radians) and `robot<k>_gripper_width` (metres), and in `meta/` `episode_ends` (the
exclusive end frame of each episode). The store is read with zarr and the images are decoded by imagecodecs.

UMI's pose is the tip's (UMI computes it from the camera's SLAM pose, `tip = camera @ T_camera_tip`); lmls
needs the camera's, so each camera pose is `tip @ T_tip_camera`, a translation with no rotation (UMI's tip frame
has the camera's axes, OpenCV's: x right, y down, z forward). Its default is UMI's own GoPro mount,
from `scripts_slam_pipeline/06_generate_dataset_plan.py`: the camera's optical centre 0.086 m above the tip
(`cam_to_center_height`) and 0.01465 + 0.205 m behind it (`cam_to_mount_offset` of a GoPro Hero 9-11 plus
`tcp_offset`). Gripper labels are closed where the finger width is below a threshold.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from lmls import geometry
from lmls.data.episode import Episode
from lmls.errors import ConfigError, SourceError
from lmls.sources.import_common import OutputConfig, write_episodes

__all__ = ["CONFIG", "UMI_TIP_TO_CAMERA", "ImportUmiConfig", "camera_poses", "open_buffer", "run"]

UMI_TIP_TO_CAMERA = (0.0, -0.086, -0.21965)
"""The GoPro's optical centre in UMI's tip frame, metres (x right, y down, z forward): 0.086 m above the tip
and 0.01465 + 0.205 m behind it (UMI's scripts_slam_pipeline/06_generate_dataset_plan.py)."""


@dataclass
class ImportUmiConfig:
    """Import a UMI replay buffer (zarr v2, DATASET.zarr.zip or a folder)."""

    source: Annotated[Path, tyro.conf.Positional]
    """UMI replay buffer: a .zarr.zip file or a zarr folder."""
    camera: str = "camera0"
    """Camera to import: data/<camera>_rgb (UMI numbers cameras camera0, camera1, ... from the right gripper)."""
    robot: str | None = None
    """The gripper whose pose and width go with the camera: data/<robot>_eef_pos, ... (None: the camera's number,
    robot0 for camera0, as UMI pairs each gripper with its wrist camera)."""
    tip_to_camera: tuple[float, float, float] = UMI_TIP_TO_CAMERA
    """The camera's optical centre in the tip frame, metres (x right, y down, z forward; UMI's GoPro mount)."""
    closed_below: float | None = None
    """Finger width, metres, below which the gripper counts as closed (None: halfway between the buffer's
    narrowest and widest width)."""
    fps: int = 60
    """Frame rate of the buffer's frames (UMI's GoPros record at 59.94 Hz; the buffer does not store it)."""
    episodes: list[int] | None = None
    """Episode indices to import (None: all)."""
    output: OutputConfig = field(default_factory=lambda: OutputConfig(out=Path("runs/from-umi")))
    """Output dataset."""

    def __post_init__(self) -> None:
        if self.fps < 1:
            raise ConfigError(f"fps must be >= 1, got {self.fps}")
        if self.closed_below is not None and self.closed_below < 0:
            raise ConfigError(f"closed_below must be >= 0 metres, got {self.closed_below}")


def open_buffer(path: Path) -> Any:
    """The replay buffer's root zarr group (read only), from a .zip or a folder; JPEG-XL decoding registered."""
    zarr, register_codecs = _modules()

    register_codecs()  # imagecodecs_jpegxl (and UMI's other image codecs) for numcodecs, which zarr uses
    path = Path(path)
    if not path.exists():
        raise SourceError(f"{path}: no such UMI replay buffer")
    try:
        store = (
            zarr.storage.ZipStore(path, mode="r") if path.is_file() else zarr.storage.LocalStore(path, read_only=True)
        )
        return zarr.open_group(store, mode="r", zarr_format=2)
    except Exception as err:  # zarr, zipfile and JSON errors alike: name the file
        raise SourceError(f"{path}: not a zarr v2 replay buffer ({type(err).__name__}: {err})") from None


def _modules() -> tuple[Any, Any]:
    try:
        import zarr
        from imagecodecs.numcodecs import register_codecs
    except ImportError as err:
        raise SourceError(f"lmls import umi needs zarr and imagecodecs ({err}): pip install 'lmls[umi]'") from None
    return zarr, register_codecs


def _frames(images: Any, span: slice, key: str, path: Path) -> np.ndarray:
    """The frames of `span`, decoded one chunk (frame) at a time so that one that does not decode is named."""
    frames = []
    for index in range(span.start, span.stop):
        try:
            frames.append(np.asarray(images[index]))
        except Exception as err:  # imagecodecs' codec errors, or a chunk missing from a damaged store
            raise SourceError(f"{path}: {key} frame {index} does not decode ({type(err).__name__}: {err})") from None
    return np.stack(frames)


def _finite(values: np.ndarray, key: str, start: int, path: Path) -> np.ndarray:
    bad = np.flatnonzero(~np.isfinite(values).all(axis=-1))
    if len(bad):
        raise SourceError(f"{path}: {key} frame {start + int(bad[0])} is not finite ({values[bad[0]].tolist()})")
    return values


def _array(root: Any, key: str, path: Path) -> Any:
    try:
        return root[key]
    except KeyError:
        group = key.partition("/")[0]
        have = sorted(root[group].array_keys()) if group in root else []
        listed = f"; {group}/ holds {', '.join(have)}" if have else f"; it has no {group}/ group"
        raise SourceError(f"{path}: no {key} in the replay buffer{listed}") from None


def camera_poses(position: np.ndarray, rotvec: np.ndarray, tip_to_camera: tuple[float, float, float]) -> np.ndarray:
    """(T, 4, 4) camera poses (OpenCV convention, world frame) from UMI's tip positions and axis-angles."""
    tips = geometry.from_rotation_vector(np.asarray(rotvec, np.float64), np.asarray(position, np.float64))
    return geometry.compose(tips, geometry.make_transform(np.eye(3), np.asarray(tip_to_camera, np.float64)))


def run(config: ImportUmiConfig) -> None:
    path = Path(config.source)
    root = open_buffer(path)
    robot = config.robot or f"robot{config.camera.removeprefix('camera')}"
    images = _array(root, f"data/{config.camera}_rgb", path)
    positions = _array(root, f"data/{robot}_eef_pos", path)
    rotations = _array(root, f"data/{robot}_eef_rot_axis_angle", path)
    widths = _array(root, f"data/{robot}_gripper_width", path)
    ends = np.asarray(_array(root, "meta/episode_ends", path)[:], np.int64)
    frames = int(images.shape[0])
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise SourceError(f"{path}: data/{config.camera}_rgb is {images.shape} {images.dtype}, not T x H x W x 3 uint8")
    for name, array, width in (("eef_pos", positions, 3), ("eef_rot_axis_angle", rotations, 3)):
        if array.shape != (frames, width):
            raise SourceError(f"{path}: data/{robot}_{name} is {array.shape}, expected ({frames}, {width})")
    if widths.shape not in ((frames,), (frames, 1)):
        raise SourceError(f"{path}: data/{robot}_gripper_width is {widths.shape}, expected ({frames}, 1)")
    if len(ends) == 0:
        raise SourceError(f"{path}: meta/episode_ends is empty")
    previous = np.concatenate([[0], ends[:-1]])
    if bad := np.flatnonzero((ends <= previous) | (ends > frames)).tolist():
        raise SourceError(
            f"{path}: meta/episode_ends[{bad[0]}] is {int(ends[bad[0]])}: each episode must end after the one before "
            f"it and within the {frames} frames"
        )
    if ends[-1] != frames:
        raise SourceError(f"{path}: meta/episode_ends ends at {int(ends[-1])}, but the buffer holds {frames} frames")
    starts = previous
    selected = config.episodes if config.episodes is not None else list(range(len(ends)))
    if bad := [k for k in selected if not 0 <= k < len(ends)]:
        raise SourceError(f"{path}: episodes {bad} do not exist (the buffer has {len(ends)})")
    width_values = _finite(np.asarray(widths[:], np.float64).reshape(frames, 1), f"data/{robot}_gripper_width", 0, path)
    width_values = width_values[:, 0]
    threshold = config.closed_below
    if threshold is None:
        threshold = float((width_values.min() + width_values.max()) / 2)

    def episodes() -> Iterator[Episode]:
        for k in selected:
            span = slice(int(starts[k]), int(ends[k]))
            position = _finite(np.asarray(positions[span], np.float64), f"data/{robot}_eef_pos", span.start, path)
            rotvec = _finite(
                np.asarray(rotations[span], np.float64), f"data/{robot}_eef_rot_axis_angle", span.start, path
            )
            poses = camera_poses(position, rotvec, config.tip_to_camera)
            yield Episode(
                images={"wrist": _frames(images, span, f"data/{config.camera}_rgb", path)},
                camera_poses=poses,
                task=config.output.task or path.name.removesuffix(".zip").removesuffix(".zarr"),
                gripper_labels=(width_values[span] < threshold).astype(np.int64),
                info={"name": f"{path.name}-{k}", "source": str(path), "source_episode": k, "robot": robot},
            )

    source = {"kind": "umi", "inputs": str(path), "camera": config.camera, "robot": robot}
    source |= {"tip_to_camera_m": list(config.tip_to_camera), "closed_below_m": threshold}
    out, count, written = write_episodes(episodes(), config.fps, config.output, "import umi", config, source)
    print(f"imported {count} episodes ({written} frames, closed below {threshold:.4f} m) -> {out}")


CONFIG = ImportUmiConfig
