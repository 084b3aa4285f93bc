"""`lmls inspect`: what is in a dataset, in numbers and in one picture.

The summary counts episodes and frames and describes the actions (step lengths,
per-axis translation, rotation per step) so a user can see whether poses and
actions are plausible; the PNG shows a few frames (first, middle, goal) of some
episodes and the 3-D camera trajectories. The digest fingerprints the contents,
so two collections (on two machines, say) can be checked to be the same.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lmls import geometry
from lmls.atomic import replaced
from lmls.data import lerobot_format as fmt
from lmls.data import schema
from lmls.data.dataset import EpisodeDataset
from lmls.errors import DatasetError

__all__ = ["DatasetSummary", "digest", "plot_dataset", "sample_episodes", "summarize"]


@dataclass
class DatasetSummary:
    """Numbers that describe a dataset (translations in millimetres, angles in degrees)."""

    root: str
    episodes: int
    frames: int
    fps: float
    stride: int
    cameras: list[str]
    image_shape: tuple[int, int, int]
    tasks: list[str]
    length_min: int
    length_mean: float
    length_max: int
    successes: int | None
    gripper_closed_fraction: float | None
    gripper_labelled_fraction: float
    step_mm_mean: float
    step_mm_p50: float
    step_mm_p95: float
    step_mm_max: float
    translation_mm_mean: list[float]
    translation_mm_std: list[float]
    rotation_deg_mean: float
    rotation_deg_max: float
    path_length_m_mean: float
    digest: dict[str, str]

    def as_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


def summarize(ds: EpisodeDataset) -> DatasetSummary:
    motions = np.concatenate([ds.motions(e) for e in range(ds.num_episodes)])
    translation_mm = motions[:, :3, 3] * 1000.0
    step_mm = np.linalg.norm(translation_mm, axis=1)
    angles = np.degrees(geometry.rotation_angle(motions))
    labels = np.concatenate([ds.gripper_labels(e) for e in range(ds.num_episodes)])
    labelled = labels >= 0
    success = [ds.success(e) for e in range(ds.num_episodes)]
    paths = [
        float(np.linalg.norm(np.diff(ds.camera_poses(e)[:, :3, 3], axis=0), axis=1).sum())
        for e in range(ds.num_episodes)
    ]
    lengths = ds.lengths
    return DatasetSummary(
        root=str(ds.root),
        episodes=ds.num_episodes,
        frames=ds.num_frames,
        fps=ds.fps,
        stride=ds.stride,
        cameras=[schema.camera_name(k) for k in ds.reader.video_keys],
        image_shape=ds.image_shape,
        tasks=list(ds.reader.tasks),
        length_min=int(lengths.min()),
        length_mean=float(lengths.mean()),
        length_max=int(lengths.max()),
        successes=None if any(s is None for s in success) else int(sum(bool(s) for s in success)),
        gripper_closed_fraction=float((labels[labelled] == 1).mean()) if labelled.any() else None,
        gripper_labelled_fraction=float(labelled.mean()),
        step_mm_mean=float(step_mm.mean()),
        step_mm_p50=float(np.median(step_mm)),
        step_mm_p95=float(np.percentile(step_mm, 95)),
        step_mm_max=float(step_mm.max()),
        translation_mm_mean=translation_mm.mean(0).round(3).tolist(),
        translation_mm_std=translation_mm.std(0).round(3).tolist(),
        rotation_deg_mean=float(angles.mean()),
        rotation_deg_max=float(angles.max()),
        path_length_m_mean=float(np.mean(paths)),
        digest=digest(ds.root),
    )


def digest(root: Path) -> dict[str, str]:
    """Fingerprints of a dataset: `data` hashes the values of every frame's columns (poses, actions, states, in
    column-name order; not the parquet bytes, which name the writer), `videos` the encoded videos byte for byte.
    A folder that is not a dataset raises DatasetError rather than hashing nothing."""
    root = Path(root)
    features = fmt.read_info(root)["features"]
    data = hashlib.sha1()
    for path in sorted((root / "data").glob("*/*.parquet")):
        table = fmt.read_parquet(path)
        for name in sorted(table.column_names):
            data.update(name.encode())
            if name not in features:
                raise DatasetError(f"{path}: column {name!r} is not among {root / fmt.INFO_PATH}'s features")
            data.update(fmt.column_to_numpy(table.column(name), features[name]["shape"]).tobytes())
    videos = hashlib.sha1()
    for path in sorted((root / "videos").rglob("*.mp4")):
        videos.update(str(path.relative_to(root)).encode())
        videos.update(path.read_bytes())
    return {"data": data.hexdigest()[:16], "videos": videos.hexdigest()[:16]}


GRIPPER_COLOURS = {1: ("closed", "tab:red"), 0: ("open", "tab:green")}
"""How a frame's gripper label is marked in the PNG (a border and its title); unlabelled frames get neither."""


def sample_episodes(count: int, wanted: int) -> list[int]:
    """Up to `wanted` episode indices spread evenly over `count` episodes (all of them when there are fewer)."""
    if count <= wanted:
        return list(range(count))
    return sorted(set(np.rint(np.linspace(0, count - 1, wanted)).astype(int).tolist()))


def plot_dataset(ds: EpisodeDataset, path: Path, episodes: int = 3, trajectories: int = 12) -> Path:
    """Writes a PNG: frames of a few episodes on top (each marked with its gripper label), a sample of the camera
    trajectories with a legend, and the step lengths of every episode below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = sample_episodes(ds.num_episodes, episodes)
    fig = plt.figure(figsize=(12, 3.0 * len(shown) + 4.5))
    grid = fig.add_gridspec(len(shown) + 1, 3, height_ratios=[1.0] * len(shown) + [1.5])
    for row, episode in enumerate(shown):
        length, labels = ds.episode_length(episode), ds.gripper_labels(episode)
        for col, (frame, label) in enumerate([(0, "first"), (length // 2, "middle"), (length - 1, "goal")]):
            ax = fig.add_subplot(grid[row, col])
            ax.imshow(ds.goal_image(episode) if label == "goal" else ds.image(episode, frame))
            state, colour = GRIPPER_COLOURS.get(int(labels[frame]), ("unlabelled", None))
            where = "" if label == "goal" else f" (frame {frame})"
            ax.set_title(f"episode {episode}: {label}{where}, gripper {state}", fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
            for spine in ax.spines.values():
                spine.set_visible(colour is not None)
                if colour is not None:
                    spine.set_edgecolor(colour)
                    spine.set_linewidth(3)
    ax3d = fig.add_subplot(grid[-1, :2], projection="3d")
    sample = sample_episodes(ds.num_episodes, trajectories)
    colours = plt.cm.viridis(np.linspace(0, 1, max(len(sample), 1)))
    for episode, colour in zip(sample, colours, strict=True):
        positions = ds.camera_poses(episode)[:, :3, 3]
        ax3d.plot(*positions.T, color=colour, linewidth=0.9, label=f"episode {episode}")
        ax3d.scatter(*positions[0], color=colour, s=8, marker="o")
        ax3d.scatter(*positions[-1], color=colour, s=16, marker="x")
    ax3d.legend(fontsize=6, ncol=2, loc="upper left", title="o start, x end", title_fontsize=7)
    every = "" if len(sample) == ds.num_episodes else f"{len(sample)} of {ds.num_episodes} episodes, evenly spaced; "
    ax3d.set_title(f"camera trajectories ({every}metres)", fontsize=9)
    ax3d.set_xlabel("x")
    ax3d.set_ylabel("y")
    ax3d.set_zlabel("z")
    ax_hist = fig.add_subplot(grid[-1, 2])
    steps = np.concatenate([ds.step_sizes(e) for e in range(ds.num_episodes)]) * 1000.0
    ax_hist.hist(steps, bins=40, color="tab:blue")
    ax_hist.set_title(f"step length per action (stride {ds.stride}), all episodes, mm", fontsize=9)
    fig.suptitle(f"{ds.root.name}: {ds.num_episodes} episodes, {ds.num_frames} frames", fontsize=11)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with replaced(path) as partial:
        fig.savefig(partial, dpi=80)
    plt.close(fig)
    return path
