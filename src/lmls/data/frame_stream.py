"""Decoding the frames of upcoming batches in DataLoader worker processes (streaming, no decoded cache).

For datasets too large to decode once into the frame cache, fine-tune training
can stream: each worker process opens the dataset itself (its own video
readers, seeking within the chunked video files), decodes the frames of one
batch, and hands them over while the model trains on the previous one.

    loader = FrameLoader(dataset_root, workers=4)
    for images in loader.batches([frames_0, frames_1, ...]):   # lists of global frame indices
        ...                                                       # (N, H, W, 3) uint8, in order
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

__all__ = ["FrameLoader"]


class _BatchFrames(Dataset):
    """Item k: the decoded frames of the k-th list of global frame indices."""

    def __init__(self, root: Path, camera: str | None, lists: Sequence[np.ndarray]) -> None:
        self.root, self.camera, self.lists = root, camera, lists
        self._dataset = None  # opened in each worker process, on first use

    def __len__(self) -> int:
        return len(self.lists)

    def __getitem__(self, k: int) -> torch.Tensor:
        from lmls.data.dataset import EpisodeDataset

        if self._dataset is None:
            self._dataset = EpisodeDataset(self.root, camera=self.camera, check_actions=False, progress=False)
        frames = [self._dataset.image_at(int(index)) for index in self.lists[k]]
        return torch.from_numpy(np.stack(frames))


class FrameLoader:
    """Streams decoded frames of given frame-index lists with `workers` processes, `prefetch` batches ahead each."""

    def __init__(self, root: Path, workers: int, camera: str | None = None, prefetch: int = 2) -> None:
        self.root, self.workers, self.camera, self.prefetch = Path(root), workers, camera, prefetch

    def batches(self, lists: Sequence[np.ndarray]) -> Iterator[np.ndarray]:
        """(N_k, H, W, 3) uint8 frames of each list, in order."""
        loader = DataLoader(
            _BatchFrames(self.root, self.camera, lists),
            batch_size=None,
            shuffle=False,
            num_workers=self.workers,
            prefetch_factor=self.prefetch if self.workers else None,
            multiprocessing_context="spawn" if self.workers else None,
        )
        for images in loader:
            yield images.numpy()
