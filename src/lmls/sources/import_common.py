"""What every importer shares: output options, frame fitting, natural sort, writing."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lmls.config_io import config_record
from lmls.data.episode import Episode
from lmls.data.video import VideoSettings
from lmls.data.writer import DatasetWriter
from lmls.errors import SourceError

__all__ = ["OutputConfig", "fit_frames", "write_episodes"]


@dataclass
class OutputConfig:
    """Where and how the imported dataset is written."""

    out: Path = Path("runs/imported")
    """Output dataset folder (LeRobot v3 layout)."""
    overwrite: bool = False
    """Replace the output folder if it exists."""
    task: str | None = None
    """Task description stored with every episode (default: the source's, or the folder name)."""
    image_size: tuple[int, int] | None = None
    """Resize frames to (height, width) pixels; None keeps the source size (odd sizes lose one row/column)."""
    video: VideoSettings = field(default_factory=VideoSettings)
    """Video encoding."""


def fit_frames(frames: np.ndarray, size: tuple[int, int] | None) -> np.ndarray:
    """(T, H, W, 3) uint8 resized to `size` (area interpolation), or cropped to even sizes."""
    import cv2

    if size is not None:
        height, width = size
        if height < 2 or width < 2 or height % 2 or width % 2:
            raise SourceError(f"image_size must be even and >= 2, got {size}")
        if frames.shape[1:3] == (height, width):
            return frames
        return np.stack([cv2.resize(f, (width, height), interpolation=cv2.INTER_AREA) for f in frames])
    height, width = frames.shape[1] // 2 * 2, frames.shape[2] // 2 * 2
    return frames[:, :height, :width]


def write_episodes(
    episodes: Iterable[Episode], fps: int, output: OutputConfig, command: str, config: object, source: dict[str, object]
) -> tuple[Path, int, int]:
    """Writes episodes atomically; returns (root, episodes, frames)."""
    writer = DatasetWriter(output.out, fps=fps, video=output.video, overwrite=output.overwrite, source=source)
    writer.attach_json("lmls_config.json", config_record(command, config))
    frames = 0
    with writer:
        for episode in episodes:
            episode.images = {k: fit_frames(v, output.image_size) for k, v in episode.images.items()}
            if output.task:
                episode.task = output.task
            writer.add_episode(episode)
            frames += episode.length
        if writer.num_episodes == 0:
            raise SourceError(f"{source.get('inputs')}: no episodes found to import")
    return Path(output.out), writer.num_episodes, frames
