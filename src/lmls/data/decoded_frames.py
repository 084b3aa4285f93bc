"""A decoded-frame cache: every frame of a camera, decoded once, memory-mapped.

Random access into compressed video decodes from the previous keyframe, which
caps reads at a few hundred frames per second on two cores. Training samples
frames at random, so the first use decodes each video sequentially into one
(N, H, W, 3) uint8 `.npy` file; later reads are memory-mapped page reads. The
cache is keyed by the dataset's path and the sizes and times of its files, so a
changed dataset is decoded anew.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np

from lmls.atomic import built_array, write_text
from lmls.data.lerobot_reader import LeRobotReader
from lmls.file_lock import locked

__all__ = ["FrameCache", "default_cache_dir"]


def default_cache_dir() -> Path:
    """$LMLS_CACHE_DIR, else ~/.cache/lmls."""
    return Path(os.environ.get("LMLS_CACHE_DIR", Path.home() / ".cache" / "lmls"))


def _fingerprint(reader: LeRobotReader, key: str) -> str:
    parts = [str(reader.root.resolve()), key]
    files = [reader.root / "meta" / "info.json", *sorted((reader.root / "videos" / key).glob("*/*.mp4"))]
    for path in files:
        stat = path.stat()
        parts.append(f"{path.name}:{stat.st_size}:{stat.st_mtime_ns}")
    return hashlib.sha1("|".join(parts).encode()).hexdigest()[:16]


class FrameCache:
    """All frames of one camera of a dataset, indexed by global frame index."""

    def __init__(self, reader: LeRobotReader, key: str, cache_dir: Path | None = None, progress: bool = False) -> None:
        self.key = key
        folder = Path(cache_dir or default_cache_dir()) / "frames" / _fingerprint(reader, key)
        self.path = folder / "frames.npy"
        done = folder / "done.json"
        # One process decodes a dataset; another asking for it meanwhile waits and then reads the finished cache.
        with locked(folder / ".lock", f"{folder}: another process is decoding {reader.root}; waiting"):
            if not done.is_file():
                self._build(reader, folder, progress)
                write_text(
                    done, json.dumps({"dataset": str(reader.root), "camera": key, "frames": int(reader.lengths.sum())})
                )
        self.frames = np.load(self.path, mmap_mode="r")

    def _build(self, reader: LeRobotReader, folder: Path, progress: bool) -> None:
        from tqdm import tqdm

        folder.mkdir(parents=True, exist_ok=True)
        height, width = reader.features[self.key]["shape"][:2]
        total = int(reader.lengths.sum())
        with built_array(self.path, np.uint8, (total, height, width, 3)) as out:  # renamed into place when complete
            for episode in tqdm(
                range(reader.num_episodes),
                desc=f"decoding {self.key}",
                unit="episode",
                disable=not progress,
                leave=False,
            ):
                rows = reader.episode_slice(episode)
                out[rows] = reader.episode_frames(episode, self.key)

    def __getitem__(self, index: int) -> np.ndarray:
        return np.asarray(self.frames[index])
