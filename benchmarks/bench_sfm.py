"""SfM benchmark: `lmls sfm` wall time per 100 frames and pose errors against the truth.

    python benchmarks/bench_sfm.py --frames 100 --out results/bench_sfm.json

Renders the textured MuJoCo scene of tests/test_sfm.py (320x240 px, an 80-degree
orbit 0.5 m from a checkerboard), encodes it as H.264 and runs `run_sfm` with the
known distance between the first and last camera centres, once with the default
options and once with the fast options the tests use. Errors: scale left for a
similarity fit, translation (cm) after a rigid fit of the camera centres,
rotation (degrees) relative to the first frame. The wall time includes decoding,
writing the dataset and video encoding. Timings are noisy on shared machines;
compare numbers from one run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from lmls.data.dataset import EpisodeDataset
from lmls.machine import describe
from lmls.sources.import_common import OutputConfig
from lmls.sources.sfm import SfmConfig, run_sfm
from test_sfm import FAST, HEIGHT, WIDTH, pose_errors, render_orbit, write_video


def bench(video: Path, truth: np.ndarray, out: Path, threads: int, options: dict[str, object]) -> dict[str, object]:
    """One `run_sfm` of `video` scaled by the first-to-last distance; its timing and pose errors."""
    frames = len(truth)
    metres = float(np.linalg.norm(truth[0, :3, 3] - truth[-1, :3, 3]))
    config = SfmConfig(
        [video],
        known_distance=(0, frames - 1, metres),
        output=OutputConfig(out=out, overwrite=True),
        **{**options, "threads": threads},  # type: ignore[arg-type]
    )
    result = run_sfm(config)
    with EpisodeDataset(result.root) as ds:
        errors = pose_errors(ds.camera_poses(0), truth)
    report = result.videos[0]
    return {
        "options": dict(options),
        "seconds": result.seconds,
        "seconds_per_100_frames": 100 * result.seconds / frames,
        "registered_frames": report.registered_frames,
        "total_frames": report.total_frames,
        "reprojection_error_px": report.reprojection_error,
        "mean_track_length": report.mean_track_length,
        **errors,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100, help="frames of the orbit")
    parser.add_argument("--threads", type=int, default=2, help="pycolmap CPU threads")
    parser.add_argument("--out", type=Path, default=Path("results/bench_sfm.json"), help="JSON output")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as work:
        frames, truth = render_orbit(Path(work) / "scene", args.frames)
        video = write_video(Path(work) / "orbit.mp4", frames)
        runs = {
            "default": bench(video, truth, Path(work) / "default", args.threads, {}),
            "fast": bench(video, truth, Path(work) / "fast", args.threads, dict(FAST)),
        }
    results = {
        "machine": describe(),
        "resolution": f"{WIDTH}x{HEIGHT}",
        "frames": args.frames,
        "threads": args.threads,
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
