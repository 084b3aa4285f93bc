"""Import image frames plus a CSV of timestamped camera poses (T265, phone VIO apps).

Each episode is a folder of images (png/jpg, in natural filename order) and a
pose CSV. The CSV has a time column and position + quaternion columns, named in
a header (timestamp/time/t, x/px/tx/pos_x..., qx/qy/qz/qw or rot_x..., optional
gripper) or, without a header, in the order t, x, y, z and the quaternion in
--quat-order. A frame's time comes from a frames CSV (filename, timestamp) if
the folder has one, else from a numeric file name, else from --fps counted from
the first pose. Poses are interpolated at the frame times (linear positions,
slerp rotations); frames farther than --max-time-gap from a pose sample are
dropped and counted.
"""

from __future__ import annotations

import csv
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from lmls import geometry
from lmls.data.episode import GRIPPER_UNLABELLED, Episode
from lmls.data.recordings import natural_key
from lmls.errors import GeometryError, SourceError
from lmls.sources.import_common import OutputConfig, fit_frames, write_episodes

__all__ = ["CONFIG", "ImportFramesConfig", "read_pose_csv", "run"]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
_ALIASES = {
    "t": ("timestamp", "time", "t", "stamp", "#timestamp", "timestamp_ns", "timestamp_s", "time_s", "ts"),
    "x": ("x", "px", "tx", "pos_x", "position_x", "p_x", "p.x", "translation_x"),
    "y": ("y", "py", "ty", "pos_y", "position_y", "p_y", "p.y", "translation_y"),
    "z": ("z", "pz", "tz", "pos_z", "position_z", "p_z", "p.z", "translation_z"),
    "qx": ("qx", "q_x", "rot_x", "orientation_x", "quat_x", "q.x", "rotation_x"),
    "qy": ("qy", "q_y", "rot_y", "orientation_y", "quat_y", "q.y", "rotation_y"),
    "qz": ("qz", "q_z", "rot_z", "orientation_z", "quat_z", "q.z", "rotation_z"),
    "qw": ("qw", "q_w", "rot_w", "orientation_w", "quat_w", "q.w", "rotation_w"),
    "gripper": ("gripper", "gripper_closed", "grip"),
}
_UNIT_SECONDS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


@dataclass
class ImportFramesConfig:
    """Import folders of image frames with a CSV of timestamped camera poses."""

    inputs: Annotated[list[Path], tyro.conf.Positional]
    """Episode folders (images + pose CSV), or folders holding episode folders."""
    poses_file: str = "poses.csv"
    """Name of the pose CSV inside each episode folder."""
    frames_file: str = "frames.csv"
    """Optional CSV (filename, timestamp) inside each folder giving each image's time."""
    time_unit: Literal["auto", "s", "ms", "us", "ns"] = "auto"
    """Unit of the timestamps; auto guesses from their magnitude (epoch s/ms/us/ns)."""
    fps: int | None = None
    """Frame rate of the stored video (and of the frames, if they have no times); None: from the frame times."""
    quat_order: Literal["xyzw", "wxyz"] = "xyzw"
    """Quaternion order of a CSV without a header (a header names the components itself). A quaternion whose norm
    is within 1% of 1 is normalised; one further off is an error naming its row."""
    pose_convention: geometry.CameraConvention = geometry.CameraConvention.OPENCV
    """Axis convention of the poses; opengl (y up, looking along -z, e.g. ARKit, T265) is converted."""
    max_time_gap: float = 0.1
    """Seconds: frames farther than this from the nearest pose sample are dropped."""
    output: OutputConfig = field(default_factory=lambda: OutputConfig(out=Path("runs/frames")))
    """Output dataset."""


def _seconds(values: np.ndarray, unit: str) -> np.ndarray:
    if unit == "auto":
        top = float(np.nanmax(np.abs(values))) if values.size else 0.0
        unit = "ns" if top > 1e17 else "us" if top > 1e14 else "ms" if top > 1e11 else "s"
    return values * _UNIT_SECONDS[unit]


def _read_rows(path: Path) -> tuple[list[str] | None, list[list[str]]]:
    if not path.is_file():
        raise SourceError(f"{path}: missing")
    try:
        with path.open(newline="", encoding="utf-8") as handle:
            rows = [[c.strip() for c in row] for row in csv.reader(handle) if row and any(c.strip() for c in row)]
    except (UnicodeDecodeError, csv.Error) as err:
        raise SourceError(f"{path}: not a text CSV ({err})") from None
    if not rows:
        raise SourceError(f"{path}: empty")
    try:
        [float(c) for c in rows[0]]
        return None, rows
    except ValueError:
        if len(rows) == 1:
            raise SourceError(f"{path}: a header and no rows") from None
        return [c.lower() for c in rows[0]], rows[1:]


def read_pose_csv(
    path: Path, quat_order: str = "xyzw", time_unit: str = "auto"
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(times in seconds (N,), poses (N, 4, 4), gripper values (N,) or None) from a pose CSV."""
    header, rows = _read_rows(path)
    if header is None:
        if any(len(r) < 8 for r in rows):
            raise SourceError(
                f"{path}: a CSV without a header needs 8 columns: t, x, y, z and a quaternion ({quat_order})"
            )
        quat_cols = [4, 5, 6, 7] if quat_order == "xyzw" else [5, 6, 7, 4]
        columns = {
            "t": 0,
            "x": 1,
            "y": 2,
            "z": 3,
            "qx": quat_cols[0],
            "qy": quat_cols[1],
            "qz": quat_cols[2],
            "qw": quat_cols[3],
        }
    else:
        columns = {}
        for name, aliases in _ALIASES.items():
            found = next((header.index(a) for a in aliases if a in header), None)
            if found is not None:
                columns[name] = found
        missing = [n for n in ("t", "x", "y", "z", "qx", "qy", "qz", "qw") if n not in columns]
        if missing:
            raise SourceError(f"{path}: no column for {', '.join(missing)} in header {header}")
    table = np.empty((len(rows), len(columns)), np.float64)
    for k, row in enumerate(rows):
        try:
            table[k] = [float(row[i]) for i in columns.values()]
        except IndexError:
            raise SourceError(f"{path}: row {k + 1} has {len(row)} columns, fewer than the header's") from None
        except ValueError as err:
            raise SourceError(f"{path}: row {k + 1} is not numeric ({err})") from None
    values = dict(zip(columns, table.T, strict=True))
    times = _seconds(values["t"], time_unit)
    if np.any(~np.isfinite(table[:, :8])):
        bad = int(np.flatnonzero(~np.isfinite(table[:, :8]).all(axis=1))[0])
        raise SourceError(f"{path}: row {bad + 1} has NaN or infinite values")
    quats = np.stack([values[k] for k in ("qx", "qy", "qz", "qw")], axis=-1)
    try:
        geometry.check_unit_quaternions(quats, "row")
    except GeometryError as err:
        raise SourceError(f"{path}: {err}") from None
    order = np.argsort(times, kind="stable")
    times = times[order]
    if np.any(np.diff(times) <= 0):
        raise SourceError(f"{path}: timestamps repeat; each pose needs its own time")
    quats = quats[order]
    position = np.stack([values[k] for k in ("x", "y", "z")], axis=-1)[order]
    try:
        poses = geometry.pose_from_position_quat(position, quats, "xyzw")
    except GeometryError as err:
        raise SourceError(f"{path}: {err}") from None
    gripper = values["gripper"][order] if "gripper" in values else None
    return times, poses, gripper


def _frame_times(folder: Path, images: list[Path], config: ImportFramesConfig, first_pose: float) -> np.ndarray:
    table = folder / config.frames_file
    if table.is_file():
        _, rows = _read_rows(table)
        by_name = {Path(r[0]).name: float(r[1]) for r in rows if len(r) >= 2}
        missing = [p.name for p in images if p.name not in by_name]
        if missing:
            raise SourceError(f"{table}: no timestamp for {missing[0]} (and {len(missing) - 1} more)")
        return _seconds(np.array([by_name[p.name] for p in images]), config.time_unit)
    try:
        return _seconds(np.array([float(p.stem) for p in images]), config.time_unit)
    except ValueError:
        pass
    if config.fps is None:
        raise SourceError(
            f"{folder}: frame times unknown: add {config.frames_file} (filename, timestamp), "
            "name the images by their timestamps, or pass --fps"
        )
    return first_pose + np.arange(len(images)) / config.fps


def _episode_folders(inputs: list[Path]) -> list[Path]:
    folders = []
    for path in inputs:
        if not path.is_dir():
            raise SourceError(f"{path}: {'not a folder' if path.exists() else 'no such folder'}")
        if any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir()):
            folders.append(path)
        else:
            folders.extend(sorted((d for d in path.iterdir() if d.is_dir()), key=natural_key))
    if not folders:
        raise SourceError(f"{', '.join(map(str, inputs))}: no folders with images ({', '.join(IMAGE_SUFFIXES)})")
    return folders


def read_episode(folder: Path, config: ImportFramesConfig) -> Episode:
    import cv2

    images = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=natural_key)
    times, poses, gripper = read_pose_csv(folder / config.poses_file, config.quat_order, config.time_unit)
    frame_times = _frame_times(folder, images, config, float(times[0]))
    after = np.clip(np.searchsorted(times, frame_times), 0, len(times) - 1)
    before = np.clip(after - 1, 0, len(times) - 1)
    gap = np.minimum(np.abs(frame_times - times[after]), np.abs(frame_times - times[before]))
    inside = (frame_times >= times[0]) & (frame_times <= times[-1]) & (gap <= config.max_time_gap)
    if inside.sum() < 2:
        raise SourceError(
            f"{folder}: only {int(inside.sum())} of {len(images)} frames fall within "
            f"{config.max_time_gap} s of a pose in {config.poses_file}; check --time-unit"
        )
    kept = [p for p, keep in zip(images, inside, strict=True) if keep]
    kept_times = frame_times[inside]
    if np.any(np.diff(kept_times) <= 0):
        raise SourceError(f"{folder}: frame times are not strictly increasing in filename order")
    frames = []
    for path in kept:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise SourceError(f"{path}: cannot read image")
        frames.append(fit_frames(image[None, ..., ::-1], config.output.image_size)[0])
    if len({f.shape for f in frames}) > 1:
        raise SourceError(f"{folder}: images have different sizes; pass --image-size H W")
    camera_poses = geometry.to_opencv_camera(
        geometry.interpolate_poses(times, poses, kept_times), config.pose_convention
    )
    labels = None
    if gripper is not None:
        nearest = np.clip(np.searchsorted(times, kept_times), 0, len(times) - 1)
        labels = np.where(np.isfinite(gripper[nearest]), (gripper[nearest] > 0.5).astype(np.int64), GRIPPER_UNLABELLED)
    if (~inside).any():
        log.warning(
            "%s: dropped %d of %d frames without a pose within %.3f s",
            folder,
            int((~inside).sum()),
            len(images),
            config.max_time_gap,
        )
    return Episode(
        images={"wrist": np.stack(frames)},
        camera_poses=camera_poses,
        task=config.output.task or folder.parent.name,
        gripper_labels=labels,
        timestamps=kept_times,
        info={"name": folder.name, "source": str(folder), "frames_dropped": int((~inside).sum())},
    )


def _stored_fps(config: ImportFramesConfig, episodes: list[Episode]) -> int:
    if config.fps is not None:
        return config.fps
    intervals = np.concatenate([np.diff(e.timestamps) for e in episodes if e.timestamps is not None])
    return max(1, round(1.0 / float(np.median(intervals)))) if intervals.size else 30


def run(config: ImportFramesConfig) -> None:
    folders = _episode_folders(config.inputs)
    first = read_episode(folders[0], config)
    fps = _stored_fps(config, [first])

    def episodes() -> Iterator[Episode]:
        yield first
        for folder in folders[1:]:
            yield read_episode(folder, config)

    root, count, frames = write_episodes(
        episodes(),
        fps,
        config.output,
        "import frames",
        config,
        {"kind": "frames+poses-csv", "inputs": [str(p) for p in config.inputs]},
    )
    print(f"imported {count} episodes ({frames} frames, video at {fps} fps) -> {root}")


CONFIG = ImportFramesConfig
