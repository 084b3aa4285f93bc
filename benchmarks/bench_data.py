"""Data benchmark: simulated collection frames/s and random-access read frames/s.

    python benchmarks/bench_data.py --episodes 10 --out results/bench_data.json

Collection: scripted-expert push episodes at 224 px from the wrist camera, with
rendering and video encoding (also the simulator + renderer alone). Reading:
uniformly random (episode, frame) requests decoded from the AV1 videos, and the
same requests from the decoded-frame cache (first build timed separately).
Timings are noisy on shared machines; compare numbers from one run.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from lmls.machine import describe

os.environ.setdefault("MUJOCO_GL", "egl")


def bench_collect(out: Path, episodes: int, image_size: int) -> dict[str, float]:
    from lmls.envs.metaworld_tasks import SimTask
    from lmls.envs.sim_camera import SimCameraConfig
    from lmls.envs.starts import episode_seed
    from lmls.sources.collect import CollectConfig, collect, record_episode

    camera = SimCameraConfig(image_size=image_size)
    with SimTask("push", camera) as task:
        start, frames = time.perf_counter(), 0
        for k in range(3):
            frames += record_episode(task, episode_seed(99, k), 300, 5, 0.0, np.random.default_rng(k)).length
        sim_fps = frames / (time.perf_counter() - start)
    result = collect(
        CollectConfig(task="push", episodes=episodes, out=out, camera=camera, progress=False, overwrite=True)
    )
    return {
        "collect_frames_per_s": result.frames_per_second,
        "collect_frames": result.frames,
        "collect_seconds": result.seconds,
        "sim_and_render_frames_per_s": sim_fps,
    }


def bench_read(root: Path, requests: int, cache_dir: Path) -> dict[str, float]:
    from lmls.data.dataset import EpisodeDataset

    ds = EpisodeDataset(root)
    rng = np.random.default_rng(0)
    episodes = rng.integers(0, ds.num_episodes, requests)
    frames = [int(rng.integers(0, ds.episode_length(int(e)))) for e in episodes]
    start = time.perf_counter()
    for episode, frame in zip(episodes, frames, strict=True):
        ds.image(int(episode), frame)
    video_fps = requests / (time.perf_counter() - start)
    start = time.perf_counter()
    cached = EpisodeDataset(root, frame_cache=True, cache_dir=cache_dir)
    build_s = time.perf_counter() - start
    start = time.perf_counter()
    for episode, frame in zip(episodes, frames, strict=True):
        cached.image(int(episode), frame)
    cache_fps = requests / (time.perf_counter() - start)
    start = time.perf_counter()
    for episode in range(ds.num_episodes):
        ds.images(episode)
    sequential_fps = ds.num_frames / (time.perf_counter() - start)
    return {
        "random_access_video_frames_per_s": video_fps,
        "random_access_cache_frames_per_s": cache_fps,
        "cache_build_seconds": build_s,
        "sequential_decode_frames_per_s": sequential_fps,
        "read_requests": requests,
        "dataset_frames": ds.num_frames,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=10, help="episodes to collect")
    parser.add_argument("--image-size", type=int, default=224, help="pixels")
    parser.add_argument("--requests", type=int, default=2000, help="random reads per reader")
    parser.add_argument("--out", type=Path, default=Path("results/bench_data.json"), help="JSON output")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "push"
        results = {
            "machine": describe(),
            "image_size": args.image_size,
            "episodes": args.episodes,
        }
        results.update(bench_collect(root, args.episodes, args.image_size))
        results.update(bench_read(root, args.requests, Path(tmp) / "cache"))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
