"""Writes episodes as a LeRobot v3.0 dataset, atomically.

Everything is written into a hidden sibling folder and moved into place by
`finalize()`; an error or an interruption leaves no half-written dataset behind.
Actions are computed here from the stored camera poses (never taken from the
source), so the `action` column and the poses cannot disagree.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from lmls import geometry
from lmls.atomic import publish_folder, staging_folder
from lmls.data import lerobot_format as fmt
from lmls.data import schema
from lmls.data.episode import GRIPPER_UNLABELLED, Episode
from lmls.data.stats import aggregate_stats, compute_image_stats, compute_stats, sample_frame_indices
from lmls.data.video import VideoEncoder, VideoSettings, probe_video
from lmls.errors import DatasetError

__all__ = ["DatasetWriter", "stored_poses"]


def stored_poses(camera_poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, 7) float32 pose rows as stored, and the (T, 4, 4) poses they decode to."""
    position, quat = geometry.pose_to_position_quat(camera_poses, "xyzw")
    rows = np.concatenate([position, quat], axis=-1).astype(np.float32)
    return rows, geometry.pose_from_position_quat(rows[:, :3], rows[:, 3:], "xyzw")


def _size_mb(path: Path) -> float:
    """Size of a file being written, MB (0 until the writer has flushed anything)."""
    return path.stat().st_size / 1e6 if path.exists() else 0.0


@dataclass
class _FileCursor:
    """The (chunk, file) being written and what is in it."""

    chunk: int = 0
    file: int = 0
    frames: int = 0


class DatasetWriter:
    """Append episodes with `add_episode`, then `finalize()` (or use it as a context manager)."""

    def __init__(
        self,
        root: Path,
        fps: int,
        *,
        video: VideoSettings | None = None,
        robot_type: str | None = None,
        overwrite: bool = False,
        source: dict[str, object] | None = None,
        data_file_size_mb: float = 100.0,
        video_file_size_mb: float = 200.0,
    ) -> None:
        self.root = Path(root)
        if self.root.exists() and not overwrite:
            raise DatasetError(f"{self.root}: already exists; choose another output or pass --overwrite")
        if fps < 1:
            raise DatasetError(f"fps must be a positive integer, got {fps}")
        self.fps = int(fps)
        self.video = video or VideoSettings()
        self.robot_type = robot_type
        self.overwrite = overwrite
        self.source = dict(source or {})
        self.data_file_size_mb = data_file_size_mb
        self.video_file_size_mb = video_file_size_mb
        self._tmp = staging_folder(self.root)
        self._features: dict[str, dict] | None = None
        self._cameras: dict[str, tuple[int, int]] = {}
        self._extras: dict[str, tuple[str, list[int]]] = {}
        self._tasks: dict[str, int] = {}
        self._rows: list[dict[str, object]] = []
        self._stats: list[dict[str, dict[str, np.ndarray]]] = []
        self._data_cursor = _FileCursor()
        self._data_writer: pq.ParquetWriter | None = None
        self._video_cursor: dict[str, _FileCursor] = {}
        self._encoders: dict[str, VideoEncoder] = {}
        self._total_frames = 0
        self._done = False
        self._meta_files: dict[str, object] = {}

    @property
    def num_episodes(self) -> int:
        return len(self._rows)

    def attach_json(self, name: str, payload: object) -> None:
        """Adds meta/<name> (JSON) to the dataset, e.g. the config of the command that wrote it."""
        if "/" in name or not name.endswith(".json"):
            raise ValueError(f"attach_json takes a plain file name ending in .json, got {name!r}")
        self._meta_files[name] = payload

    # --- schema ----------------------------------------------------------------------------

    def _define_features(self, episode: Episode) -> dict[str, dict]:
        features: dict[str, dict] = {}
        for name, frames in episode.images.items():
            height, width = frames.shape[1:3]
            self._cameras[schema.camera_key(name)] = (height, width)
            features[schema.camera_key(name)] = {
                "dtype": "video",
                "shape": [height, width, 3],
                "names": ["height", "width", "channels"],
                "info": None,
            }
        features[schema.POSE_KEY] = {"dtype": "float32", "shape": [7], "names": schema.POSE_NAMES}
        features[schema.ACTION_KEY] = {"dtype": "float32", "shape": [12], "names": schema.ACTION_NAMES}
        features[schema.GRIPPER_KEY] = {"dtype": "int64", "shape": [1], "names": None}
        features[schema.CAPTURE_TIME_KEY] = {"dtype": "float32", "shape": [1], "names": None}
        for name, values in episode.extras.items():
            if "/" in name or name in features or name in fmt.DEFAULT_FEATURES:
                raise DatasetError(f"extra feature name {name!r} is reserved or contains '/'")
            dtype = {"b": "bool", "i": "int64", "u": "int64"}.get(np.asarray(values).dtype.kind, "float32")
            shape = [int(np.prod(np.asarray(values).shape[1:], dtype=int))]
            self._extras[name] = (dtype, shape)
            features[name] = {"dtype": dtype, "shape": shape, "names": None}
        return {**features, **fmt.DEFAULT_FEATURES}

    def _check_same_schema(self, episode: Episode, where: str) -> None:
        got = {schema.camera_key(k): v.shape[1:3] for k, v in episode.images.items()}
        if got != self._cameras:
            raise DatasetError(f"{where}: cameras {got} differ from the dataset's {self._cameras}")
        if set(episode.extras) != set(self._extras):
            raise DatasetError(
                f"{where}: extra features {sorted(episode.extras)} differ from the dataset's {sorted(self._extras)}"
            )

    # --- writing ---------------------------------------------------------------------------

    def add_episode(self, episode: Episode) -> int:
        """Writes one episode; returns its index."""
        index = len(self._rows)
        where = f"episode {index} ({episode.info.get('name', 'unnamed')})"
        episode.validate(where)
        if self._features is None:
            self._features = self._define_features(episode)
        else:
            self._check_same_schema(episode, where)
        length = episode.length
        task_index = self._tasks.setdefault(episode.task, len(self._tasks))
        pose_rows, poses = stored_poses(episode.camera_poses)
        motions = np.concatenate([geometry.relative_transforms(poses), geometry.identity((1,))])
        frame_index = np.arange(length)
        capture = (
            episode.timestamps - episode.timestamps[0] if episode.timestamps is not None else frame_index / self.fps
        )
        labels = episode.gripper_labels if episode.gripper_labels is not None else np.full(length, GRIPPER_UNLABELLED)
        values: dict[str, np.ndarray] = {
            schema.POSE_KEY: pose_rows,
            schema.ACTION_KEY: geometry.encode_action(motions, "matrix"),
            schema.GRIPPER_KEY: np.asarray(labels, dtype=np.int64),
            schema.CAPTURE_TIME_KEY: np.asarray(capture, dtype=np.float64),
            **{k: np.asarray(v).reshape(length, -1) for k, v in episode.extras.items()},
            "timestamp": frame_index / self.fps,
            "frame_index": frame_index,
            "episode_index": np.full(length, index),
            "index": self._total_frames + frame_index,
            "task_index": np.full(length, task_index),
        }
        row = self._write_data(values, length)
        for key, frames in episode.images.items():
            row.update(self._write_video(schema.camera_key(key), frames))
        self._stats.append(self._episode_stats(values, episode))
        row.update(
            {
                "episode_index": index,
                "tasks": [episode.task],
                "length": length,
                "dataset_from_index": self._total_frames,
                "dataset_to_index": self._total_frames + length,
                schema.EPISODE_SUCCESS_KEY: episode.success,
                schema.EPISODE_GOAL_KEY: length - 1 if episode.goal_frame_index is None else episode.goal_frame_index,
                schema.EPISODE_INFO_KEY: json.dumps(episode.info, default=str),
            }
        )
        self._rows.append(row)
        self._total_frames += length
        return index

    def _write_data(self, values: dict[str, np.ndarray], length: int) -> dict[str, object]:
        assert self._features is not None
        columns = {
            k: fmt.arrow_column(values[k], f["dtype"], f["shape"])
            for k, f in self._features.items()
            if f["dtype"] != "video"
        }
        table = pa.table(columns)
        cursor = self._data_cursor
        path = self._tmp / fmt.DATA_PATH.format(chunk_index=cursor.chunk, file_index=cursor.file)
        if self._data_writer is not None and _size_mb(path) >= self.data_file_size_mb:
            self._data_writer.close()
            self._data_writer = None
            cursor.chunk, cursor.file = fmt.next_file_index(cursor.chunk, cursor.file)
            cursor.frames = 0
            path = self._tmp / fmt.DATA_PATH.format(chunk_index=cursor.chunk, file_index=cursor.file)
        if self._data_writer is None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(path, table.schema, compression="snappy")
        self._data_writer.write_table(table)
        cursor.frames += length
        return {"data/chunk_index": cursor.chunk, "data/file_index": cursor.file}

    def _write_video(self, key: str, frames: np.ndarray) -> dict[str, object]:
        cursor = self._video_cursor.setdefault(key, _FileCursor())
        encoder = self._encoders.get(key)
        if encoder is not None and encoder.bytes_written / 1e6 >= self.video_file_size_mb:
            encoder.close()
            cursor.chunk, cursor.file = fmt.next_file_index(cursor.chunk, cursor.file)
            cursor.frames = 0
            encoder = None
        if encoder is None:
            path = self._tmp / fmt.VIDEO_PATH.format(video_key=key, chunk_index=cursor.chunk, file_index=cursor.file)
            height, width = frames.shape[1:3]
            encoder = self._encoders[key] = VideoEncoder(path, self.fps, width, height, self.video)
        start = cursor.frames
        for frame in frames:
            encoder.write(frame)
        cursor.frames += len(frames)
        return {
            f"videos/{key}/chunk_index": cursor.chunk,
            f"videos/{key}/file_index": cursor.file,
            f"videos/{key}/from_timestamp": start / self.fps,
            f"videos/{key}/to_timestamp": cursor.frames / self.fps,
        }

    def _episode_stats(self, values: dict[str, np.ndarray], episode: Episode) -> dict[str, dict[str, np.ndarray]]:
        stats = {k: compute_stats(v.astype(np.float64).reshape(len(v), -1)) for k, v in values.items()}
        for key, frames in episode.images.items():
            stats[schema.camera_key(key)] = compute_image_stats(frames[sample_frame_indices(len(frames))])
        return stats

    # --- finishing -------------------------------------------------------------------------

    def _close_files(self) -> None:
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None
        for encoder in self._encoders.values():
            encoder.close()
        self._encoders.clear()

    def finalize(self) -> Path:
        """Writes the metadata and moves the dataset into place; returns its root."""
        if self._done:
            return self.root
        if not self._rows:
            self.abort()
            raise DatasetError(f"{self.root}: no episodes were added; nothing written")
        assert self._features is not None
        self._close_files()
        for key in self._cameras:
            first = self._tmp / fmt.VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
            probed = probe_video(first)
            self._features[key]["info"] = {
                "video.height": probed["height"],
                "video.width": probed["width"],
                "video.codec": self.video.codec_label,
                "video.pix_fmt": probed["pix_fmt"],
                "video.is_depth_map": False,
                "video.fps": self.fps,
                "video.channels": 3,
                "has_audio": False,
            }
        self._write_episodes()
        aggregated = {k: aggregate_stats([s[k] for s in self._stats]) for k in self._stats[0]}
        fmt.write_json(
            self._tmp / fmt.STATS_PATH, {k: {s: v.tolist() for s, v in st.items()} for k, st in aggregated.items()}
        )
        fmt.write_tasks(self._tmp / fmt.TASKS_PATH, list(self._tasks))
        fmt.write_json(self._tmp / fmt.INFO_PATH, self._info())
        for name, payload in self._meta_files.items():
            fmt.write_json(self._tmp / "meta" / name, payload)
        publish_folder(self._tmp, self.root)  # the old dataset stays whole until the new one replaces it
        self._done = True
        return self.root

    def _write_episodes(self) -> None:
        columns: dict[str, list] = {}
        for row, stats in zip(self._rows, self._stats, strict=True):
            full = dict(row)
            for feature, st in stats.items():
                for name, value in st.items():
                    full[f"stats/{feature}/{name}"] = np.asarray(value).tolist()
            full["meta/episodes/chunk_index"] = 0
            full["meta/episodes/file_index"] = 0
            for key, value in full.items():
                columns.setdefault(key, []).append(value)
        table = pa.Table.from_pydict(columns)
        path = self._tmp / fmt.EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path, compression="snappy")

    def _info(self) -> dict[str, object]:
        first_camera = next(iter(self._cameras))
        return {
            "codebase_version": fmt.CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self._rows),
            "total_frames": self._total_frames,
            "total_tasks": len(self._tasks),
            "chunks_size": fmt.CHUNKS_SIZE,
            "data_files_size_in_mb": self.data_file_size_mb,
            "video_files_size_in_mb": self.video_file_size_mb,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self._rows)}"},
            "data_path": fmt.DATA_PATH,
            "video_path": fmt.VIDEO_PATH,
            "features": self._features,
            "lmls": {
                "format_version": schema.LMLS_FORMAT_VERSION,
                "pose_camera": first_camera,
                "pose_convention": "opencv: transform_camera_to_world, x right, y down, z forward",
                "pose_quaternion_order": "xyzw",
                "action": "T_{t,t+1} = P_t^-1 P_{t+1} in the camera frame at t, first three rows; "
                "identity at the last frame",
                "source": self.source,
            },
        }

    def abort(self) -> None:
        """Discards everything written so far."""
        self._close_files()
        shutil.rmtree(self._tmp, ignore_errors=True)
        self._done = True

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        if exc_type is not None or not self._rows:
            self.abort()
        else:
            self.finalize()
