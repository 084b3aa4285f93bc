"""Shared fixtures: small synthetic episodes and datasets the tests write themselves."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

# torch's triton carries its own LLVM. Imported after pycolmap has run in the same process (test_sfm, then a test
# whose imports load triton), its static initialisers were seen to crash in free(); imported first, they do not.
with contextlib.suppress(ImportError):
    import triton  # noqa: F401

from lmls import geometry
from lmls.data.episode import Episode
from lmls.data.writer import DatasetWriter


def random_trajectory(length: int, rng: np.random.Generator, rotate: bool = True) -> np.ndarray:
    """(length, 4, 4) camera poses: a random walk of small rigid steps."""
    poses = [geometry.make_transform(geometry.quat_to_matrix(rng.normal(size=4), "xyzw"), rng.normal(size=3))]
    for _ in range(length - 1):
        small = np.r_[rng.normal(scale=0.03, size=3), 1.0] if rotate else np.array([0, 0, 0, 1.0])
        step = geometry.make_transform(geometry.quat_to_matrix(small, "xyzw"), rng.normal(scale=0.01, size=3))
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def frame_pattern(index: int, height: int, width: int) -> np.ndarray:
    """A frame that survives lossy video: smooth gradients whose offset encodes `index`."""
    rows, cols = np.mgrid[:height, :width]
    frame = np.empty((height, width, 3), np.uint8)
    frame[..., 0] = (index * 11) % 200 + 20
    frame[..., 1] = (cols * 200 // max(width - 1, 1)).astype(np.uint8)
    frame[..., 2] = (rows * 200 // max(height - 1, 1)).astype(np.uint8)
    return frame


def make_episode(length: int = 12, seed: int = 0, size: tuple[int, int] = (32, 48), task: str = "push") -> Episode:
    rng = np.random.default_rng(seed)
    images = np.stack([frame_pattern(seed * 100 + t, *size) for t in range(length)])
    return Episode(
        images={"wrist": images},
        camera_poses=random_trajectory(length, rng),
        task=task,
        gripper_labels=(np.arange(length) >= length // 2).astype(np.int64),
        success=True,
        extras={
            "observation.environment_state": rng.normal(size=(length, 5)).astype(np.float32),
            "next.success": np.arange(length) == length - 1,
        },
        info={"name": f"synthetic-{seed}", "seed": seed},
    )


def write_dataset(root: Path, episodes: list[Episode], fps: int = 10, **kwargs: object) -> Path:
    with DatasetWriter(root, fps=fps, **kwargs) as writer:
        for episode in episodes:
            writer.add_episode(episode)
    return root


@pytest.fixture
def episodes() -> list[Episode]:
    return [make_episode(12 + 3 * k, seed=k, task=f"task {k % 2}") for k in range(3)]


@pytest.fixture
def dataset_root(tmp_path: Path, episodes: list[Episode]) -> Path:
    return write_dataset(tmp_path / "ds", episodes)


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LMLS_CACHE_DIR", str(tmp_path / "cache"))


def assert_same_weights(a: Path, b: Path) -> None:
    """The runs (or checkpoints) `a` and `b` hold the same weights, bit for bit."""
    import torch
    from safetensors.torch import load_file

    def last(path: Path) -> Path:
        path = Path(path)
        return path if (path / "model.safetensors").is_file() else path / "checkpoints" / "last"

    wa, wb = load_file(last(a) / "model.safetensors"), load_file(last(b) / "model.safetensors")
    assert wa.keys() == wb.keys()
    for key in wa:
        torch.testing.assert_close(wa[key], wb[key], rtol=0, atol=0, msg=key)
