"""Longer collections of every task (`make test-slow`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lmls.data.dataset import EpisodeDataset
from lmls.envs.metaworld_tasks import TASKS
from lmls.envs.sim_camera import SimCameraConfig
from lmls.sources.collect import CollectConfig, collect

pytestmark = pytest.mark.slow


# Command noise of about 2 mm a step: Meta-World's action unit is 1 cm, the knob's (TRANSLATION_UNIT) 2 cm.
NOISE = {"knob": 0.1}


@pytest.mark.parametrize(
    "task", [n for n in TASKS.names() if not n.startswith("metaworld:")]
)  # metaworld:NAME: test_collect
def test_ten_episodes_of_every_task(task: str, tmp_path: Path) -> None:
    result = collect(
        CollectConfig(
            task=task,
            episodes=10,
            out=tmp_path / task,
            camera=SimCameraConfig(image_size=64),
            action_noise=NOISE.get(task, 0.2),
            progress=False,
        )
    )
    assert result.kept == 10
    assert result.discarded <= 5  # the experts succeed at least ~90% of the time, with mild noise too
    ds = EpisodeDataset(tmp_path / task, stride=5)
    for episode in range(ds.num_episodes):
        assert ds.success(episode)
        hand = ds.feature(episode, "observation.environment_state")[:, :3]
        positions = ds.camera_poses(episode)[:, :3, 3]
        if task == "knob":  # the Panda's hand turns, so its camera swings round it: their distance stays fixed
            assert np.ptp(np.linalg.norm(positions - hand, axis=1)) < 3e-3
        else:  # the Sawyer's hand only translates, and its camera with it
            np.testing.assert_allclose(positions - positions[0], hand - hand[0], atol=3e-3)
