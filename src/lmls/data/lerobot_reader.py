"""Reads any LeRobot v3.x dataset: metadata, per-frame columns, and video frames.

This is the layout-level reader; `lmls.data.dataset.EpisodeDataset` adds lmls's
meaning (poses, actions, goals) on top. It reads datasets LeRobot wrote (AV1
videos decode through libdav1d) as well as those lmls wrote.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from lmls.data import lerobot_format as fmt
from lmls.data.video import VideoReader, decode_frames
from lmls.errors import DatasetError

__all__ = ["LeRobotReader"]


class LeRobotReader:
    """Metadata and frames of the LeRobot v3 dataset at `root`."""

    def __init__(self, root: Path, max_open_videos: int = 8) -> None:
        self.root = Path(root)
        self.info = fmt.read_info(self.root)
        self.fps = int(self.info["fps"])
        self.features: dict[str, dict] = self.info["features"]
        self.video_keys = [k for k, f in self.features.items() if f.get("dtype") == "video"]
        self.tasks = fmt.read_tasks(self.root / fmt.TASKS_PATH)
        self.episodes = self._read_episodes()
        self.num_episodes = len(self.episodes["episode_index"])
        self.lengths = np.asarray(self.episodes["length"], dtype=np.int64)
        self.from_index = np.asarray(self.episodes["dataset_from_index"], dtype=np.int64)
        self._data_files = sorted((self.root / "data").glob("*/*.parquet"))
        if not self._data_files:
            raise DatasetError(f"{self.root / 'data'}: no data parquet files (data/chunk-NNN/file-NNN.parquet)")
        self._columns: dict[str, np.ndarray] = {}
        self._readers: OrderedDict[Path, VideoReader] = OrderedDict()
        self._max_open = max_open_videos
        self._check_counts()

    # --- metadata --------------------------------------------------------------------------

    def _read_episodes(self) -> dict[str, list]:
        files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'meta/episodes'}: no episode metadata files")
        tables = []
        for path in files:
            table = fmt.read_parquet(path)
            tables.append(table.select([c for c in table.column_names if not c.startswith("stats/")]))
        try:
            table = pa.concat_tables(tables, promote_options="default")
        except fmt.PARQUET_ERRORS as err:
            raise DatasetError(f"{files[0].parent}: episode tables that do not fit together ({err})") from None
        for required in ("episode_index", "length", "dataset_from_index", "dataset_to_index"):
            if required not in table.column_names:
                raise DatasetError(f"{files[0]}: the column {required!r} is missing")
        columns = {name: table.column(name).to_pylist() for name in table.column_names}
        if columns["episode_index"] != list(range(len(columns["episode_index"]))):
            raise DatasetError(f"{files[0]}: episode_index must run 0..N-1 in row order")
        return columns

    def _check_counts(self) -> None:
        rows = sum(_parquet_rows(p) for p in self._data_files)
        if rows != int(self.info["total_frames"]) or rows != int(self.lengths.sum()):
            raise DatasetError(
                f"{self.root}: inconsistent lengths: {rows} frames in data/, total_frames "
                f"{self.info['total_frames']} in meta/info.json, {int(self.lengths.sum())} in meta/episodes"
            )
        if self.num_episodes != int(self.info["total_episodes"]):
            raise DatasetError(
                f"{self.root / fmt.INFO_PATH}: total_episodes is {self.info['total_episodes']} "
                f"but meta/episodes lists {self.num_episodes}"
            )
        for key in self.video_keys:
            if f"videos/{key}/from_timestamp" not in self.episodes:
                raise DatasetError(f"{self.root / 'meta/episodes'}: no videos/{key}/from_timestamp column")

    # --- per-frame columns -----------------------------------------------------------------

    def column(self, key: str) -> np.ndarray:
        """All frames' values of a non-video feature: (N,) or (N, D)."""
        if key not in self._columns:
            feature = self.features.get(key)
            if feature is None or feature.get("dtype") == "video":
                available = [k for k, f in self.features.items() if f.get("dtype") != "video"]
                raise DatasetError(f"{self.root}: no per-frame feature {key!r}; available: {', '.join(available)}")
            parts = []
            for path in self._data_files:
                try:
                    parts.append(fmt.column_to_numpy(pq.read_table(path, columns=[key]).column(key), feature["shape"]))
                except fmt.PARQUET_ERRORS as err:
                    raise DatasetError(f"{path}: cannot read column {key!r} ({type(err).__name__}: {err})") from None
            self._columns[key] = np.concatenate(parts)
        return self._columns[key]

    def episode_slice(self, episode: int) -> slice:
        """Rows of `episode` in the concatenated data files."""
        if not 0 <= episode < self.num_episodes:
            raise DatasetError(f"{self.root}: episode {episode} does not exist (0..{self.num_episodes - 1})")
        start = int(self.from_index[episode])
        return slice(start, start + int(self.lengths[episode]))

    def episode_column(self, episode: int, key: str) -> np.ndarray:
        return self.column(key)[self.episode_slice(episode)]

    def episode_task(self, episode: int) -> str:
        task_index = int(self.episode_column(episode, "task_index")[0])
        return self.tasks[task_index]

    # --- video -----------------------------------------------------------------------------

    def video_path(self, episode: int, key: str) -> Path:
        template = self.info.get("video_path") or fmt.VIDEO_PATH
        return self.root / template.format(
            video_key=key,
            chunk_index=int(self.episodes[f"videos/{key}/chunk_index"][episode]),
            file_index=int(self.episodes[f"videos/{key}/file_index"][episode]),
        )

    def _frame_time(self, episode: int, key: str, frame: int) -> float:
        start = float(self.episodes[f"videos/{key}/from_timestamp"][episode])
        return start + frame / self.fps

    def _reader(self, path: Path) -> VideoReader:
        reader = self._readers.pop(path, None)
        if reader is None:
            reader = VideoReader(path, tolerance_s=0.4 / self.fps)
            if len(self._readers) >= self._max_open:
                _, oldest = self._readers.popitem(last=False)
                oldest.close()
        self._readers[path] = reader
        return reader

    def frame(self, episode: int, frame: int, key: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame `frame` of `episode` from video feature `key`."""
        if key not in self.video_keys:
            raise DatasetError(f"{self.root}: no camera {key!r}; available: {', '.join(self.video_keys)}")
        if not 0 <= frame < int(self.lengths[episode]):
            raise DatasetError(
                f"{self.root}: frame {frame} is outside episode {episode} (length {int(self.lengths[episode])})"
            )
        path = self.video_path(episode, key)
        return self._check_shape(self._reader(path).frame_at(self._frame_time(episode, key, frame))[None], key, path)[0]

    def _check_shape(self, frames: np.ndarray, key: str, path: Path) -> np.ndarray:
        """`frames` (T, H, W, 3), refused unless each has the size info.json gives the camera."""
        expected = tuple(int(v) for v in self.features[key].get("shape", ())[:2])
        if len(expected) == 2 and frames.shape[1:3] != expected:
            raise DatasetError(
                f"{path}: decodes to {frames.shape[2]} x {frames.shape[1]} frames, and {fmt.INFO_PATH} gives {key} "
                f"{expected[1]} x {expected[0]} (a damaged or replaced video?)"
            )
        return frames

    def episode_frames(self, episode: int, key: str) -> np.ndarray:
        """All (T, H, W, 3) frames of `episode`, decoded sequentially."""
        length = int(self.lengths[episode])
        start = self._frame_time(episode, key, 0)
        path = self.video_path(episode, key)
        frames = [f for _, f in decode_frames(path, start - 0.4 / self.fps, start + (length - 0.4) / self.fps)]
        if len(frames) != length:
            raise DatasetError(
                f"{path}: episode {episode} has {len(frames)} decodable frames, expected {length} (truncated video?)"
            )
        if len({f.shape for f in frames}) > 1:
            raise DatasetError(f"{path}: episode {episode}'s frames change size mid-video (a damaged video?)")
        return self._check_shape(np.stack(frames), key, path)

    def lmls_section(self) -> dict:
        """info.json's "lmls" section ({} for datasets lmls did not write)."""
        section = self.info.get("lmls", {})
        return section if isinstance(section, dict) else {}

    def episode_info(self, episode: int, key: str = "lmls/info") -> dict:
        raw = self.episodes.get(key, [None] * self.num_episodes)[episode]
        return json.loads(raw) if raw else {}

    def close(self) -> None:
        for reader in self._readers.values():
            reader.close()
        self._readers.clear()


def _parquet_rows(path: Path) -> int:
    """The row count in a parquet file's footer; DatasetError naming the file when it is not readable parquet."""
    try:
        return pq.ParquetFile(path).metadata.num_rows
    except fmt.PARQUET_ERRORS as err:
        raise DatasetError(f"{path}: cannot read ({type(err).__name__}: {err})") from None
