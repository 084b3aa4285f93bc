"""Trunk features of dataset frames, for every trainer (LMLS and the baselines).

Frozen mode looks features up in the `TrunkFeatureCache` (one random augmented
view per sample in training, the centre view in validation); fine-tune mode
decodes, augments and encodes the frames every step, so gradients reach the
trunk. Methods trained on the same dataset, trunk and augmentation share the
cache, so a benchmark cell encodes its frames once.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lmls.data.dataset import EpisodeDataset
from lmls.models.encoder import Trunk
from lmls.training.augment import apply_augment, augment_params, center_view
from lmls.training.config import AugmentConfig
from lmls.training.feature_cache import TrunkFeatureCache

__all__ = ["FrameFeatures"]


class FrameFeatures:
    """features(frames) -> (B, F) trunk features, from the cache (frozen) or the trunk (fine-tune)."""

    def __init__(
        self,
        ds: EpisodeDataset,
        trunk: Trunk,
        augment_config: AugmentConfig,
        frozen: bool,
        views: int,
        seed: int,
        device: torch.device,
        cache_dir: Path | None = None,
        progress: bool = True,
    ) -> None:
        self.ds, self.trunk, self.augment, self.views, self.device = ds, trunk, augment_config, views, device
        self.channels_last = False
        """Fine-tune mode on CUDA: feed the trunk channels-last images (set by the trainer)."""
        self._batch: dict[int, np.ndarray] = {}
        """Fine-tune mode: the current batch's frames, decoded elsewhere (a streaming FrameLoader), by global index."""
        self._kept: dict[int, np.ndarray] = {}
        """Fine-tune mode: frames decoded once and kept for the whole run (G's labelled frames)."""
        self.cache = (
            TrunkFeatureCache(ds, trunk, augment_config, views, seed, device, cache_dir, progress=progress)
            if frozen
            else None
        )

    def __call__(
        self, frames: np.ndarray, generator: torch.Generator, train: bool, rows: np.ndarray | None = None
    ) -> torch.Tensor:
        """(B,) global frame indices -> features of a random training view (or the centre view).

        The random draws are made for all B frames; with `rows`, only those frames are
        encoded (a data-parallel process's share of a global batch): (len(rows), F)."""
        if self.cache is not None:
            views = (
                torch.randint(1, self.views + 1, (len(frames),), generator=generator).numpy()
                if train
                else np.zeros(len(frames), dtype=np.int64)
            )
            if rows is not None:
                frames, views = frames[rows], views[rows]
            return self.cache.lookup(frames, views).to(self.device)
        params = augment_params(len(frames), self.augment, generator) if train else None
        if rows is not None:
            frames = frames[rows]
            params = None if params is None else {k: v[torch.from_numpy(rows)] for k, v in params.items()}
        images = torch.from_numpy(np.stack([self._image(int(f)) for f in frames]))
        x = apply_augment(images, self.augment, params) if params is not None else center_view(images, self.augment)
        x = x.to(self.device)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return self.trunk(x)

    def _image(self, index: int) -> np.ndarray:
        decoded = self._batch.get(index)
        if decoded is None:
            decoded = self._kept.get(index)
        return decoded if decoded is not None else self.ds.image_at(index)

    def provide(self, frames: np.ndarray, images: np.ndarray, keep: bool = False) -> None:
        """Frames decoded elsewhere: the next batch's (replacing the previous batch's), or kept for the run."""
        decoded = {int(index): image for index, image in zip(frames, images, strict=True)}
        if keep:
            self._kept.update(decoded)
        else:
            self._batch = decoded

    def statistics(self, frames: np.ndarray, seed: int, limit: int = 2048) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-feature (mean, std) of centre-view features of up to `limit` of `frames`."""
        frames = np.unique(frames)
        if len(frames) > limit:
            frames = np.sort(np.random.default_rng([seed, 43]).choice(frames, limit, replace=False))
        was_training = self.trunk.training
        self.trunk.eval()  # statistics must not move batch-norm running statistics
        with torch.no_grad():
            features = torch.cat(
                [self(frames[i : i + 256], torch.Generator(), train=False) for i in range(0, len(frames), 256)]
            )
        self.trunk.train(was_training)
        return features.mean(0), features.std(0)
