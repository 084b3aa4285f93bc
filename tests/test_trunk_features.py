"""The frame and trunk feature caches: two builders of one cache at once (two bench jobs, one per core) compute
it once; the second waits for the first and reads what it wrote. The optimised trunk's features are the eager
trunk's."""

from __future__ import annotations

import copy
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import lmls.data.trunk_features as trunk_features_module
from lmls.atomic import built_array
from lmls.data.augment import augment, center_view
from lmls.data.config import AugmentConfig
from lmls.data.dataset import EpisodeDataset
from lmls.data.decoded_frames import FrameCache
from lmls.data.lerobot_reader import LeRobotReader
from lmls.data.trunk_features import TrunkFeatureCache
from lmls.file_lock import locked
from lmls.models.encoder import make_trunk


def _in_thread(build, results: list) -> threading.Thread:
    thread = threading.Thread(target=lambda: results.append(build()))
    thread.start()
    return thread


def test_a_lock_held_elsewhere_makes_the_next_holder_wait(tmp_path: Path) -> None:
    order: list[str] = []
    with locked(tmp_path / "deep" / ".lock"):  # the folder is made
        waiter = threading.Thread(target=lambda: (locked(tmp_path / "deep" / ".lock").__enter__(), order.append("b")))
        waiter.start()
        time.sleep(0.3)
        order.append("a")  # still first: the other holder is waiting
    waiter.join(10)
    assert order == ["a", "b"]


def test_a_second_trunk_feature_builder_waits_and_reads_the_first_ones_cache(
    dataset_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each store (centre views, augmented views) is built once. The second builder asks while the first
    builds the centre views, waits, and reads them; the augmented store is built by whichever takes its lock
    first, and the other waits for it and reads it."""
    ds = EpisodeDataset(dataset_root, progress=False)
    config = AugmentConfig(input_size=32)
    first = make_trunk()
    second = copy.deepcopy(first)  # the same weights: the same cache key
    folder, cpu = tmp_path / "features", torch.device("cpu")
    building, forward_first = threading.Event(), first.forward

    def slow_first(x: torch.Tensor) -> torch.Tensor:
        building.set()
        time.sleep(0.05)
        return forward_first(x)

    first.forward = slow_first  # type: ignore[method-assign]
    built: dict[Path, list[str]] = {}

    def counted_build(path: Path, *args, **kwargs):
        built.setdefault(path, []).append(threading.current_thread().name)
        return built_array(path, *args, **kwargs)

    monkeypatch.setattr(trunk_features_module, "built_array", counted_build)
    made: list[TrunkFeatureCache] = []
    builder = _in_thread(lambda: TrunkFeatureCache(ds, first, config, 1, 0, cpu, folder, 8, False), made)
    assert building.wait(30)
    cache = TrunkFeatureCache(ds, second, config, 1, 0, cpu, folder, 8, False)  # asks while the first builds
    builder.join(60)
    assert made and cache.path == made[0].path and cache.augmented_path == made[0].augmented_path
    assert sorted(built) == sorted([cache.path, cache.augmented_path])
    assert all(len(by) == 1 for by in built.values())  # each store computed once
    assert built[cache.path] == [builder.name]  # the second waited for the first's centre views
    np.testing.assert_array_equal(cache.centre, made[0].centre)
    np.testing.assert_array_equal(cache.augmented, made[0].augmented)
    assert not list(cache.path.parent.glob("*partial*"))  # no scratch file left behind


def test_a_second_frame_cache_builder_waits_and_reads_the_first_ones_cache(dataset_root: Path, tmp_path: Path) -> None:
    first, second = LeRobotReader(dataset_root), LeRobotReader(dataset_root)
    key, folder = first.video_keys[0], tmp_path / "frames"
    building, calls = threading.Event(), {"first": 0, "second": 0}
    decode_first, decode_second = first.episode_frames, second.episode_frames

    def slow_first(episode: int, camera: str) -> np.ndarray:
        calls["first"] += 1
        building.set()
        time.sleep(0.1)
        return decode_first(episode, camera)

    def counted_second(episode: int, camera: str) -> np.ndarray:
        calls["second"] += 1
        return decode_second(episode, camera)

    first.episode_frames, second.episode_frames = slow_first, counted_second  # type: ignore[method-assign]
    made: list[FrameCache] = []
    builder = _in_thread(lambda: FrameCache(first, key, folder), made)
    assert building.wait(30)
    cache = FrameCache(second, key, folder)  # asks while the first decodes
    builder.join(60)
    assert made and cache.path == made[0].path and len(cache.frames) == int(first.lengths.sum())
    assert calls["first"] == first.num_episodes and calls["second"] == 0  # decoded once
    np.testing.assert_array_equal(cache.frames, made[0].frames)
    assert not list(cache.path.parent.glob("*partial*"))


def test_the_cache_holds_the_eager_trunks_features_of_every_view(dataset_root: Path, tmp_path: Path) -> None:
    ds = EpisodeDataset(dataset_root, progress=False)
    config = AugmentConfig(input_size=64)
    torch.manual_seed(0)
    trunk = make_trunk(pool_grid=2)  # random weights with running statistics: batch-norm folding matters
    for module in trunk.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
    cache = TrunkFeatureCache(ds, trunk, config, 2, 3, torch.device("cpu"), tmp_path / "features", 8, False)
    frames = cache.frames[:8]
    images = torch.from_numpy(np.stack([ds.image_at(int(f)) for f in frames]))
    generator = torch.Generator().manual_seed(int(np.random.SeedSequence([3, 1, 0]).generate_state(1)[0]))
    with torch.no_grad():
        centre = trunk.eval()(center_view(images, config)).numpy()
        view_1 = trunk(augment(images, config, generator)).numpy()
    np.testing.assert_allclose(cache.centre[:8], centre, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(cache.augmented[:8, 0], view_1, rtol=1e-4, atol=1e-4)
    assert np.abs(centre - view_1).max() > 1e-2  # the views differ, so the comparison can tell them apart
    lookup = cache.lookup(frames[:3], np.array([0, 1, 2])).numpy()
    np.testing.assert_array_equal(lookup, [cache.centre[0], cache.augmented[1, 0], cache.augmented[2, 1]])


def test_centre_views_are_shared_across_seeds_and_a_centre_only_cache_makes_no_augmented_views(
    dataset_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from lmls.data import trunk_features

    ds = EpisodeDataset(dataset_root, progress=False)
    config, cpu, folder = AugmentConfig(input_size=32), torch.device("cpu"), tmp_path / "features"
    trunk = make_trunk()
    passes = {"n": 0}
    real = trunk_features.encoder_path

    def counting(*args: object) -> object:  # the cache's trunk, its batches counted
        net = real(*args)

        def run(x: torch.Tensor) -> torch.Tensor:
            passes["n"] += 1
            return net(x)

        return run

    monkeypatch.setattr(trunk_features, "encoder_path", counting)
    seed_0 = TrunkFeatureCache(ds, trunk, config, 2, 0, cpu, folder, 8, False)
    batches = -(-len(seed_0.frames) // 8)
    assert passes["n"] == 3 * batches  # the centre view and two augmented views of every batch
    seed_1 = TrunkFeatureCache(ds, trunk, config, 2, 1, cpu, folder, 8, False)
    assert passes["n"] == 5 * batches  # only seed 1's augmented views are new
    assert seed_1.path == seed_0.path and seed_1.augmented_path != seed_0.augmented_path
    assert np.abs(np.asarray(seed_1.augmented) - np.asarray(seed_0.augmented)).max() > 1e-3
    centre_only = TrunkFeatureCache(ds, trunk, config, 0, 7, cpu, folder, 8, False)
    assert passes["n"] == 5 * batches and centre_only.augmented is None  # read from the shared store
    np.testing.assert_array_equal(centre_only.centre, seed_0.centre)
    with pytest.raises(KeyError, match="centre views only"):
        centre_only.lookup(centre_only.frames[:2], np.array([0, 1]))


def test_an_encoder_path_other_than_traced_or_eager_builds_a_cache_of_its_own(
    dataset_root: Path, tmp_path: Path, monkeypatch
) -> None:
    """traced and eager features agree to float rounding and share one store; bf16's differ and are kept apart,
    so a cache never mixes features of two precisions. Where the CPU has no bf16 instructions, bf16 falls back
    to channels-last fp32, and its features are kept as channels-last's."""
    from lmls.models import encoder as encoder_module

    monkeypatch.setattr(encoder_module, "cpu_flags", lambda: {"avx512_bf16"})
    ds = EpisodeDataset(dataset_root, progress=False)
    config, cpu, folder = AugmentConfig(input_size=32), torch.device("cpu"), tmp_path / "features"
    trunk = make_trunk()
    traced = TrunkFeatureCache(ds, trunk, config, 0, 0, cpu, folder, 8, False)
    eager = TrunkFeatureCache(ds, trunk, config, 0, 0, cpu, folder, 8, False, encoder="eager")
    bf16 = TrunkFeatureCache(ds, trunk, config, 0, 0, cpu, folder, 8, False, encoder="bf16")
    assert eager.path == traced.path and bf16.path != traced.path
    reference, low = np.asarray(traced.centre), np.asarray(bf16.centre)
    cosine = (reference * low).sum(1) / (np.linalg.norm(reference, axis=1) * np.linalg.norm(low, axis=1))
    assert cosine.min() > 0.99 and not np.array_equal(reference, low)
    monkeypatch.setattr(encoder_module, "cpu_flags", lambda: {"avx2"})
    fell_back = TrunkFeatureCache(ds, trunk, config, 0, 0, cpu, folder, 8, False, encoder="bf16")
    channels_last = TrunkFeatureCache(ds, trunk, config, 0, 0, cpu, folder, 8, False, encoder="channels-last")
    assert fell_back.path == channels_last.path != bf16.path


def test_int8_calibrates_on_frames_spread_over_the_whole_dataset(dataset_root: Path) -> None:
    from lmls.data.trunk_features import calibration_images

    ds = EpisodeDataset(dataset_root, progress=False)
    view = AugmentConfig(input_size=32)
    images = calibration_images(ds, view, count=6)
    assert images.shape == (6, 3, 32, 32)
    first = center_view(torch.from_numpy(ds.image(0, 0))[None], view)[0]
    last_episode = ds.num_episodes - 1
    last = center_view(torch.from_numpy(ds.image(last_episode, ds.episode_length(last_episode) - 1))[None], view)[0]
    torch.testing.assert_close(images[0], first)  # the dataset's first frame and its last
    torch.testing.assert_close(images[-1], last)
    torch.testing.assert_close(calibration_images(ds, view, count=6), images)  # the same frames every time
    assert len(calibration_images(ds, view, count=10**6)) == sum(ds.episode_length(e) for e in range(ds.num_episodes))
