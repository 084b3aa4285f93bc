"""Trunk features of dataset frames, for every trainer (LMLS and the baselines) and the distance-only planner.

`TrunkFeatures` gives features(frames) -> (B, F): frozen mode looks them up in
the `TrunkFeatureCache` (one random augmented view per sample in training, the
centre view in validation); fine-tune mode decodes, augments and encodes the
frames every step, so gradients reach the trunk. Methods trained on the same
dataset, trunk and augmentation share the cache, so a benchmark cell encodes
its frames once.

The cache holds frozen-trunk features of every used frame, memory-mapped on
disk: the centre crop (validation, statistics, IQL) in one store that every
training seed shares, and V random training augmentations, drawn from
(seed, view, frame) so that a rebuilt cache is identical, in another. The
stores are keyed by the dataset, the trunk's weights, the augmentation
settings and the stride (the augmented one by the seed and V too), and are
reused across runs: the paper's 500-epoch schedule then trains only the head,
F and G on these. The trunk runs traced and frozen on a CPU by default
(`inference_trunk`, as the controllers run it); its features equal the eager
trunk's to about 1e-5, so caches built either way are interchangeable and the
key does not say which. The other encoder paths (`encoder_path`: channels-last,
compile, bf16, int8 calibrated on `calibration_images`) are keyed by name.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import torch

from lmls.atomic import built_array, write_text
from lmls.data.augment import apply_augment, augment, augment_params, center_view
from lmls.data.config import AugmentConfig
from lmls.data.dataset import EpisodeDataset
from lmls.data.decoded_frames import default_cache_dir
from lmls.file_lock import locked
from lmls.models.encoder import Trunk, available_path, encoder_path

__all__ = ["TrunkFeatureCache", "TrunkFeatures", "calibration_images", "trunk_fingerprint", "used_frames"]

CALIBRATION_FRAMES = 64
"""Frames the int8 trunk observes to set its activation ranges."""


def trunk_fingerprint(trunk: Trunk) -> str:
    """A hash of the trunk's weights and buffers."""
    digest = hashlib.sha1()
    for name, tensor in sorted(trunk.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]


def used_frames(ds: EpisodeDataset) -> np.ndarray:
    """Global indices of the sub-sampled frames of every episode."""
    return np.concatenate(
        [int(ds.reader.from_index[e]) + np.arange(ds.episode_length(e)) * ds.stride for e in range(ds.num_episodes)]
    )


def calibration_images(ds: EpisodeDataset, view: AugmentConfig, count: int = CALIBRATION_FRAMES) -> torch.Tensor:
    """(count, 3, S, S) centre views of sub-sampled frames spread evenly over the dataset, in episode order: what
    the int8 trunk calibrates on (the same frames for the feature cache and for the controllers)."""
    frames = [(e, t) for e in range(ds.num_episodes) for t in range(ds.episode_length(e))]
    picks = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(np.int64)
    images = np.stack([ds.image(*frames[int(k)]) for k in picks])
    return center_view(torch.from_numpy(images), view)


class TrunkFeatureCache:
    """Frozen-trunk features of every used frame: the centre view, and `views` random augmented views.

    Two memory-mapped stores, each built once under its own lock: the centre views
    (keyed by the dataset, trunk, augmentation settings, stride and camera, so every
    training seed and method shares them) and, with views >= 1, the augmented views
    (keyed by those and the seed and V as well). A consumer of centre views only
    (IQL; statistics) asks for views=0 and costs one trunk pass per frame."""

    def __init__(
        self,
        ds: EpisodeDataset,
        trunk: Trunk,
        augment_config: AugmentConfig,
        views: int,
        seed: int,
        device: torch.device,
        cache_dir: Path | None = None,
        batch_size: int = 64,
        progress: bool = True,
        encoder: str = "traced",
    ) -> None:
        if views < 0:
            raise ValueError(f"views must be >= 0, got {views}")
        encoder = available_path(encoder, device)  # a fallback's features are keyed as what computed them
        self.frames = used_frames(ds)
        self.views = views
        self._row = np.full(int(ds.reader.lengths.sum()), -1, dtype=np.int64)
        self._row[self.frames] = np.arange(len(self.frames))
        shared = {
            "dataset": str(ds.root.resolve()),
            "info": (ds.root / "meta/info.json").stat().st_mtime_ns,
            "trunk": trunk_fingerprint(trunk),
            "pool_grid": trunk.pool_grid,
            "augment": augment_config.__dict__,
            "stride": ds.stride,
            "camera": ds.camera_key,
        } | ({} if encoder in ("traced", "eager") else {"encoder": encoder})
        root = Path(cache_dir or default_cache_dir()) / "features"
        inference = None

        def store(key: dict, shape: tuple[int, ...], build) -> Path:
            nonlocal inference
            text = json.dumps(key, sort_keys=True)
            folder = root / hashlib.sha1(text.encode()).hexdigest()[:16]
            path = folder / "features.npy"
            # One process builds a key; another asking for it meanwhile waits and then reads the finished store.
            with locked(folder / ".lock", f"{folder}: another process is computing these trunk features; waiting"):
                if not (folder / "done.json").is_file():
                    folder.mkdir(parents=True, exist_ok=True)
                    if inference is None:
                        calibration = calibration_images(ds, augment_config) if encoder == "int8" else None
                        inference = encoder_path(
                            trunk.to(device), augment_config.input_size, device, encoder, calibration
                        )
                    with built_array(path, np.float32, shape) as out:  # renamed in when complete
                        build(inference, out)
                    write_text(folder / "done.json", text)
            return path

        dim = trunk.feature_dim
        self.path = store(
            {**shared, "store": "centre"},
            (len(self.frames), dim),
            lambda net, out: self._fill(ds, net, augment_config, seed, 0, device, batch_size, out, progress),
        )
        self.centre = np.load(self.path, mmap_mode="r")
        self.augmented_path: Path | None = None
        self.augmented: np.ndarray | None = None
        if views:
            self.augmented_path = store(
                {**shared, "store": "augmented", "views": views, "seed": seed},
                (len(self.frames), views, dim),
                lambda net, out: self._fill(ds, net, augment_config, seed, views, device, batch_size, out, progress),
            )
            self.augmented = np.load(self.augmented_path, mmap_mode="r")

    def _fill(
        self,
        ds: EpisodeDataset,
        trunk: torch.nn.Module,
        config: AugmentConfig,
        seed: int,
        views: int,
        device: torch.device,
        batch_size: int,
        out: np.ndarray,
        progress: bool,
    ) -> None:
        """Writes the centre views (views=0) or augmented views 1..views of every frame into `out`."""
        from tqdm import tqdm

        chunks = range(0, len(self.frames), batch_size)
        label = f"trunk features ({views} augmented views)" if views else "trunk features (centre views)"
        with torch.inference_mode():
            for start in tqdm(chunks, desc=label, unit="batch", disable=not progress, leave=False):
                frames = self.frames[start : start + batch_size]
                images = torch.from_numpy(np.stack([ds.image_at(int(f)) for f in frames]))
                if not views:
                    out[start : start + len(frames)] = trunk(center_view(images, config).to(device)).cpu().numpy()
                for view in range(1, views + 1):
                    generator = torch.Generator().manual_seed(
                        int(np.random.SeedSequence([seed, view, start]).generate_state(1)[0])
                    )
                    x = augment(images, config, generator).to(device)
                    out[start : start + len(frames), view - 1] = trunk(x).cpu().numpy()

    def rows(self, frames: np.ndarray) -> np.ndarray:
        rows = self._row[frames]
        if np.any(rows < 0):
            raise KeyError("a requested frame is not in the feature cache")
        return rows

    def lookup(self, frames: np.ndarray, views: np.ndarray) -> torch.Tensor:
        """(B,) frames and (B,) views (0: the centre view, 1..V: an augmented one) -> (B, F) float32 features."""
        rows, views = self.rows(frames), np.asarray(views)
        if self.augmented is None or not views.any():
            if views.any():
                raise KeyError("an augmented view was asked for, but this cache holds centre views only")
            return torch.from_numpy(np.ascontiguousarray(self.centre[rows]))
        out = np.empty((len(rows), self.centre.shape[1]), np.float32)
        centre = views == 0
        out[centre] = self.centre[rows[centre]]
        out[~centre] = self.augmented[rows[~centre], views[~centre] - 1]
        return torch.from_numpy(out)

    def centre_features(self) -> np.ndarray:
        """(N, F) centre-view features of every cached frame (for statistics)."""
        return np.asarray(self.centre)


class TrunkFeatures:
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
        encoder: str = "traced",
    ) -> None:
        self.ds, self.trunk, self.augment, self.views, self.device = ds, trunk, augment_config, views, device
        self.channels_last = False
        """Fine-tune mode on CUDA: feed the trunk channels-last images (set by the trainer)."""
        self._batch: dict[int, np.ndarray] = {}
        """Fine-tune mode: the current batch's frames, decoded elsewhere (a streaming FrameLoader), by global index."""
        self._kept: dict[int, np.ndarray] = {}
        """Fine-tune mode: frames decoded once and kept for the whole run (G's labelled frames)."""
        self.cache = (
            TrunkFeatureCache(
                ds, trunk, augment_config, views, seed, device, cache_dir, progress=progress, encoder=encoder
            )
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
            if train and not self.views:
                raise ValueError("training views were asked of a feature cache built with views=0")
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
