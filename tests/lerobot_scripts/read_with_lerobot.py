"""Opens a dataset with LeRobot's own LeRobotDataset and prints what it reads as JSON.

Usage: python read_with_lerobot.py ROOT BACKEND      (BACKEND: pyav or torchcodec)
"""

import json
import os
import sys

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot.datasets.lerobot_dataset import LeRobotDataset

root, backend = sys.argv[1], sys.argv[2]
ds = LeRobotDataset(repo_id="local/lmls", root=root, video_backend=backend)
camera = next(k for k in ds.meta.video_keys)
out = {
    "len": len(ds),
    "episodes": ds.num_episodes,
    "fps": ds.fps,
    "features": sorted(ds.features),
    "frames": {},
    "poses": {},
    "actions": {},
    "tasks": {},
}
for i in range(len(ds)):
    item = ds[i]
    out["frames"][i] = (item[camera] * 255.0).mean(dim=(1, 2)).tolist()  # per-channel mean, 0-255
    out["poses"][i] = item["observation.camera_pose"].tolist()
    out["actions"][i] = item["action"].tolist()
    out["tasks"][i] = item["task"]
window = LeRobotDataset(
    repo_id="local/lmls",
    root=root,
    video_backend=backend,
    delta_timestamps={camera: [-1 / ds.fps, 0.0], "action": [0.0, 1 / ds.fps]},
)
out["window_shapes"] = [list(window[1][camera].shape), list(window[1]["action"].shape)]
out["stats_camera_mean_shape"] = list(ds.meta.stats[camera]["mean"].shape)
print(json.dumps(out))
