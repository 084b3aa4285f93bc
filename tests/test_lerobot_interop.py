"""Interoperability with LeRobot itself (opt-in: `make test-lerobot`).

LeRobot 0.4.4 pins an older torch, so it lives in its own virtual environment
(.venv-lerobot) and these tests drive it through subprocesses: LeRobot's own
LeRobotDataset must open what lmls writes, and lmls must read what LeRobot's own
writer produces.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lmls import geometry
from lmls.data.dataset import EpisodeDataset
from lmls.data.lerobot_reader import LeRobotReader

from conftest import make_episode, write_dataset

pytestmark = pytest.mark.lerobot

SCRIPTS = Path(__file__).parent / "lerobot_scripts"
REPO = Path(__file__).resolve().parents[1]


def lerobot_python() -> str:
    python = os.environ.get("LMLS_LEROBOT_PYTHON", str(REPO / ".venv-lerobot" / "bin" / "python"))
    if not Path(python).is_file():
        pytest.fail(f"LeRobot's Python {python} is missing; run `make test-lerobot`, which creates it")
    return python


def lerobot(*args: str) -> str:
    result = subprocess.run(
        [lerobot_python(), *args],
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_CACHE": "/tmp/lmls-hf-cache"},
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return result.stdout


def backends() -> list[str]:
    found = ["pyav"]
    probe = subprocess.run(
        [lerobot_python(), "-c", "from torchcodec.decoders import VideoDecoder"], capture_output=True, timeout=120
    )
    if probe.returncode == 0:  # torchcodec needs the system's FFmpeg libraries
        found.append("torchcodec")
    return found


def test_lerobot_opens_what_lmls_writes(tmp_path: Path) -> None:
    episodes = [make_episode(9 + k, seed=k, size=(32, 48), task=f"task {k}") for k in range(3)]
    root = write_dataset(tmp_path / "lmls", episodes, fps=10)
    ds = EpisodeDataset(root)
    for backend in backends():
        seen = json.loads(lerobot(str(SCRIPTS / "read_with_lerobot.py"), str(root), backend).splitlines()[-1])
        assert seen["len"] == ds.num_frames and seen["episodes"] == 3 and seen["fps"] == 10
        assert seen["window_shapes"] == [[2, 3, 32, 48], [2, 12]]
        assert seen["stats_camera_mean_shape"] == [3, 1, 1]
        index = 0
        for episode in range(3):
            frames = ds.images(episode)
            poses = ds.reader.episode_column(episode, "observation.camera_pose")
            actions = ds.reader.episode_column(episode, "action")
            for frame in range(len(frames)):
                key = str(index)
                np.testing.assert_allclose(seen["frames"][key], frames[frame].reshape(-1, 3).mean(0), atol=1.0)
                np.testing.assert_allclose(seen["poses"][key], poses[frame], atol=1e-6)
                np.testing.assert_allclose(seen["actions"][key], actions[frame], atol=1e-6)
                assert seen["tasks"][key] == f"task {episode}"
                index += 1


def test_lmls_reads_what_lerobot_writes(tmp_path: Path) -> None:
    root = tmp_path / "lerobot"
    lerobot(str(SCRIPTS / "make_fixture.py"), str(root))
    reader = LeRobotReader(root)
    assert reader.info["features"]["observation.images.wrist"]["info"]["video.codec"] == "av1"
    frames = np.concatenate([reader.episode_frames(e, "observation.images.wrist") for e in range(2)])
    np.testing.assert_allclose(frames.reshape(21, -1).mean(1), (9 * np.arange(21)) % 256, atol=3)
    from lmls.sources.import_common import OutputConfig
    from lmls.sources.import_lerobot import ImportLeRobotConfig, run

    run(
        ImportLeRobotConfig(
            source=root,
            gripper_key="observation.state",
            gripper_index=7,
            output=OutputConfig(out=tmp_path / "imported"),
        )
    )
    imported = EpisodeDataset(tmp_path / "imported")
    np.testing.assert_allclose(geometry.rotation_angle(imported.motions(0)), 0.05, atol=1e-5)
    np.testing.assert_array_equal(imported.gripper_labels(0), (np.arange(12) >= 6).astype(int))
