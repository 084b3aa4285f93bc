"""`lmls eval --rerun FILE.rrd`: the evaluation's rollouts as a Rerun recording, in the layout of a dataset's
(`lmls.data.rerun_views`), on the `step` timeline (each episode's controller step):

- `world/episode_NNN/camera`: the wrist camera's pose, frustum and the observation it acted on;
- `world/episode_NNN/camera/candidates`: every candidate motion's end point in the camera's frame, coloured by
  the distance F predicts it reaches (dark: nearest the goal), with the values themselves (`distances`);
- `world/episode_NNN/action`: the chosen motion as an arrow, in the world;
- `world/episode_NNN/trajectory`: the camera's path over the episode (static);
- `episode_NNN/goal`: the goal image (static); `episode_NNN/observation`: the image acted on;
- `episode_NNN/distance`, `predicted_distance`, `gripper_probability`, `gripper_close`: the controller's numbers
  (LMLS: d(i_t, i_g), the plan's predicted distance, G's probability);
- `episode_NNN/sim/<key>`: the simulator's numbers after the step, among them the true distance to success
  (Meta-World's `obj_to_target`), `success` and the reward.

Each episode is logged by the process that ran it into a file of its own; `merge` joins them into one recording.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import numpy as np

from lmls.atomic import replaced
from lmls.data.rerun_views import JPEG_QUALITY, episode_colour, log_camera, recording, rerun_sdk

__all__ = ["candidate_points", "log_rollout", "merge"]

_NUMBERS = ("distance", "predicted_distance", "gripper_probability")


def candidate_points(controller: Any) -> np.ndarray | None:
    """(N, 3) end points of the controller's candidate motions in the camera frame, metres (None: it has none)."""
    from lmls import geometry

    candidates = getattr(controller, "candidates", None)
    if candidates is None:
        return None
    values = candidates.cpu().numpy().astype(np.float64)
    return geometry.decode_action(values, controller.encoding, step_size=controller.step_size)[:, :3, 3]


def _colours(values: np.ndarray) -> np.ndarray:
    from matplotlib import colormaps

    span = float(values.max() - values.min()) or 1.0
    return (255 * colormaps["viridis"]((values - values.min()) / span)[:, :3]).astype(np.uint8)


def log_rollout(
    path: Path,
    recording_id: str,
    episode: int,
    episodes: int,
    steps: list[dict],
    goal: np.ndarray,
    fov_deg: float,
    points: np.ndarray | None,
) -> None:
    """Writes episode `episode`'s steps (what `run_episode` gathered for the view) to the .rrd file `path`."""
    rr = rerun_sdk()

    name = f"episode_{episode:03d}"
    with recording(path, recording_id) as stream:
        stream.log(
            f"{name}/goal", rr.Image(np.ascontiguousarray(goal)).compress(jpeg_quality=JPEG_QUALITY), static=True
        )
        path_points = np.array([s["pose"][:3, 3] for s in steps])
        colour = [episode_colour(episode, episodes)]
        stream.log(f"world/{name}/trajectory", rr.LineStrips3D([path_points], colors=colour), static=True)
        for k, step in enumerate(steps):
            stream.set_time("step", sequence=k)
            pose = step["pose"]
            log_camera(stream, f"world/{name}/camera", pose, step["image"], fov_deg)
            image = rr.Image(np.ascontiguousarray(step["image"])).compress(jpeg_quality=JPEG_QUALITY)
            stream.log(f"{name}/observation", image)
            world_step = pose[:3, :3] @ step["motion"][:3, 3]  # the camera-frame motion's translation, in the world
            stream.log(f"world/{name}/action", rr.Arrows3D(origins=[pose[:3, 3]], vectors=[world_step]))
            distances = step["info"].get("candidate_distances")
            if distances is not None and points is not None:
                values = np.asarray(distances, np.float64)
                stream.log(
                    f"world/{name}/camera/candidates",
                    rr.Points3D(points, colors=_colours(values), radii=0.0005),
                    rr.AnyValues(distances=values),
                )
            for key in _NUMBERS:
                value = step["info"].get(key)
                if isinstance(value, int | float | np.floating) and np.isfinite(value):
                    stream.log(f"{name}/{key}", rr.Scalars(float(value)))
            if step["gripper_close"] is not None:
                stream.log(f"{name}/gripper_close", rr.Scalars(float(step["gripper_close"])))
            for key, value in step["sim"].items():
                stream.log(f"{name}/sim/{key}", rr.Scalars(float(value)))


def merge(parts: list[Path], path: Path, recording_id: str) -> Path:
    """Joins the episodes' .rrd files into one recording at `path` (written whole); returns it."""
    rerun_sdk()
    from rerun.chunk import LazyChunkStream, RrdReader

    from lmls.data.rerun_views import APPLICATION

    streams = [RrdReader(part).stream() for part in parts]
    with replaced(Path(path)) as partial:
        LazyChunkStream.merge(*streams).write_rrd(partial, application_id=APPLICATION, recording_id=recording_id)
    return Path(path)


def new_recording_id() -> str:
    return f"eval-{uuid.uuid4().hex[:12]}"
