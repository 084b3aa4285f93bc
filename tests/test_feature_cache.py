"""The frame and trunk feature caches: two builders of one cache at once (two bench slices, one per core) both
finish."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch

from lmls.data.dataset import EpisodeDataset
from lmls.data.frame_cache import FrameCache
from lmls.data.lerobot_reader import LeRobotReader
from lmls.models.encoder import make_trunk
from lmls.training.augment import AugmentConfig
from lmls.training.feature_cache import TrunkFeatureCache


def test_a_second_builder_finishing_first_does_not_break_the_first(dataset_root: Path, tmp_path: Path) -> None:
    ds = EpisodeDataset(dataset_root, progress=False)
    config = AugmentConfig(input_size=32)
    first = make_trunk()
    second = copy.deepcopy(first)  # the same weights: the same cache key
    folder, cpu = tmp_path / "features", torch.device("cpu")
    other: list[TrunkFeatureCache] = []
    forward = first.forward

    def forward_then_race(x: torch.Tensor) -> torch.Tensor:
        if not other:  # half-way through the first build, another builder of the same cache runs to the end
            other.append(TrunkFeatureCache(ds, second, config, 1, 0, cpu, folder, 8, False))
        return forward(x)

    first.forward = forward_then_race  # type: ignore[method-assign]
    cache = TrunkFeatureCache(ds, first, config, 1, 0, cpu, folder, 8, False)
    assert other and cache.path == other[0].path
    np.testing.assert_array_equal(cache.features, other[0].features)
    assert not list(cache.path.parent.glob("*partial*"))  # neither builder left its scratch file behind


def test_a_second_frame_cache_builder_finishing_first_does_not_break_the_first(
    dataset_root: Path, tmp_path: Path
) -> None:
    first, second = LeRobotReader(dataset_root), LeRobotReader(dataset_root)
    key, folder = first.video_keys[0], tmp_path / "frames"
    other: list[FrameCache] = []
    decode = first.episode_frames

    def decode_then_race(episode: int, camera: str) -> np.ndarray:
        if not other:  # half-way through the first build (a pretrain beside a bench cell), another one finishes
            other.append(FrameCache(second, key, folder))
        return decode(episode, camera)

    first.episode_frames = decode_then_race  # type: ignore[method-assign]
    cache = FrameCache(first, key, folder)
    assert other and cache.path == other[0].path and len(cache.frames) == int(first.lengths.sum())
    np.testing.assert_array_equal(cache.frames, other[0].frames)
    assert not list(cache.path.parent.glob("*partial*"))
