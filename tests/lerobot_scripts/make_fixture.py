"""Writes a small dataset with LeRobot's own API (run with LeRobot 0.4.4's Python).

Usage: python make_fixture.py ROOT      (ROOT must not exist)

Two episodes (12 and 9 frames, 10 fps, AV1 video 64x96). Frame g (global index) is
a uniform grey of value (9 g) % 256. observation.state holds the camera pose
[x, y, z, qx, qy, qz, qw] followed by a gripper value: at frame t the camera is at
(0.01 t, 0.002 t, 0) rotated by 0.05 t rad about z; the gripper is 1 from t = 6 on.
"""

import math
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

FEATURES = {
    "observation.images.wrist": {"dtype": "video", "shape": (64, 96, 3), "names": ["height", "width", "channels"]},
    "observation.state": {
        "dtype": "float32",
        "shape": (8,),
        "names": ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"],
    },
    "action": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
}


def state(t: int) -> np.ndarray:
    half = 0.025 * t
    return np.array([0.01 * t, 0.002 * t, 0.0, 0.0, 0.0, math.sin(half), math.cos(half), float(t >= 6)], np.float32)


def main() -> None:
    root = Path(sys.argv[1])
    ds = LeRobotDataset.create(
        repo_id="local/fixture", fps=10, features=FEATURES, root=root, use_videos=True, video_backend="pyav"
    )
    frame = 0
    for length in (12, 9):
        for t in range(length):
            ds.add_frame(
                {
                    "observation.images.wrist": np.full((64, 96, 3), (9 * frame) % 256, np.uint8),
                    "observation.state": state(t),
                    "action": np.array([0.01, 0.002, 0.0], np.float32),
                    "task": "push the puck",
                }
            )
            frame += 1
        ds.save_episode()
    ds.finalize()
    print("wrote", root)


if __name__ == "__main__":
    main()
