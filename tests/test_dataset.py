"""The episode dataset: LeRobot v3 layout on disk, round trips, sub-sampling, bad input."""

from __future__ import annotations

import dataclasses
import json
import shutil
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from lmls import geometry
from lmls.data import lerobot_format as fmt
from lmls.data import schema
from lmls.data.dataset import EpisodeDataset
from lmls.data.episode import Episode
from lmls.data.inspect import digest
from lmls.data.writer import DatasetWriter
from lmls.errors import DatasetError

from conftest import make_episode, write_dataset

CODEC_TOLERANCE = 6.0
"""Mean absolute error (0-255 scale) allowed between written and decoded frames."""


def test_round_trip_poses_actions_labels_images(dataset_root: Path, episodes: list[Episode]) -> None:
    ds = EpisodeDataset(dataset_root)
    assert ds.num_episodes == 3
    assert ds.num_frames == sum(e.length for e in episodes)
    for index, episode in enumerate(episodes):
        np.testing.assert_allclose(ds.camera_poses(index), episode.camera_poses, atol=2e-6)
        expected = geometry.relative_transforms(episode.camera_poses)
        np.testing.assert_allclose(ds.motions(index), expected, atol=1e-5)
        np.testing.assert_allclose(ds.actions(index, "matrix"), geometry.encode_action(expected, "matrix"), atol=1e-5)
        np.testing.assert_allclose(ds.actions(index, "translation"), expected[:, :3, 3], atol=1e-5)
        np.testing.assert_array_equal(ds.gripper_labels(index), episode.gripper_labels)
        np.testing.assert_allclose(
            ds.feature(index, "observation.environment_state"), episode.extras["observation.environment_state"]
        )
        decoded = ds.images(index)
        assert decoded.shape == episode.images["wrist"].shape and decoded.dtype == np.uint8
        assert np.abs(decoded.astype(float) - episode.images["wrist"]).mean() < CODEC_TOLERANCE
        for frame in (0, episode.length // 2, episode.length - 1):  # random access agrees with sequential
            np.testing.assert_array_equal(ds.image(index, frame), decoded[frame])
        np.testing.assert_array_equal(ds.goal_image(index), decoded[-1])
        assert ds.task(index) == episode.task
        assert ds.success(index) is True
        assert ds.episode_info(index)["seed"] == index


def test_frames_are_distinguishable_after_decoding(dataset_root: Path, episodes: list[Episode]) -> None:
    # Each frame's red channel encodes its index; decoding must return that frame, not a neighbour.
    ds = EpisodeDataset(dataset_root)
    for frame in range(episodes[1].length):
        red = ds.image(1, frame)[..., 0].astype(float).mean()
        assert abs(red - episodes[1].images["wrist"][frame, ..., 0].mean()) < 3.0


def test_stride_subsamples_frames_and_recomputes_actions(dataset_root: Path, episodes: list[Episode]) -> None:
    ds = EpisodeDataset(dataset_root, stride=5)
    poses = episodes[2].camera_poses
    assert ds.episode_length(2) == len(poses[::5])
    np.testing.assert_allclose(ds.camera_poses(2), poses[::5], atol=2e-6)
    np.testing.assert_allclose(ds.motions(2), geometry.relative_transforms(poses[::5]), atol=1e-5)
    full = EpisodeDataset(dataset_root)
    np.testing.assert_array_equal(ds.image(2, 1), full.image(2, 5))
    assert ds.fps == pytest.approx(2.0)
    np.testing.assert_allclose(ds.step_sizes(2), np.linalg.norm(ds.actions(2, "translation"), axis=1))
    assert ds.all_actions("direction").shape == (sum(ds.episode_length(e) - 1 for e in range(3)), 3)


def test_layout_matches_lerobot_v3(dataset_root: Path) -> None:
    for relative in (
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
        "videos/observation.images.wrist/chunk-000/file-000.mp4",
    ):
        assert (dataset_root / relative).is_file(), relative
    info = json.loads((dataset_root / fmt.INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["total_episodes"] == 3 and info["total_frames"] == 12 + 15 + 18 and info["total_tasks"] == 2
    assert info["splits"] == {"train": "0:3"}
    video = info["features"]["observation.images.wrist"]
    assert video["dtype"] == "video" and video["shape"] == [32, 48, 3]
    assert video["names"] == ["height", "width", "channels"]
    assert video["info"]["video.codec"] == "av1" and video["info"]["video.fps"] == 10
    assert info["features"][schema.POSE_KEY]["names"] == schema.POSE_NAMES
    for key in fmt.DEFAULT_FEATURES:
        assert info["features"][key]["shape"] == [1]
    data = pq.read_table(dataset_root / "data/chunk-000/file-000.parquet")
    non_video = {k for k, f in info["features"].items() if f["dtype"] != "video"}
    assert set(data.column_names) == non_video  # LeRobot refuses undeclared columns
    assert pa.types.is_fixed_size_list(data.schema.field(schema.ACTION_KEY).type)
    assert data.column("index").to_pylist() == list(range(45))
    episodes = pq.read_table(dataset_root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert episodes["episode_index"] == [0, 1, 2]
    assert episodes["dataset_from_index"] == [0, 12, 27] and episodes["dataset_to_index"] == [12, 27, 45]
    assert episodes["videos/observation.images.wrist/from_timestamp"] == [0.0, 1.2, 2.7]
    assert np.asarray(episodes["stats/observation.images.wrist/mean"][0]).shape == (3, 1, 1)
    stats = json.loads((dataset_root / fmt.STATS_PATH).read_text())
    assert np.asarray(stats["observation.images.wrist"]["std"]).shape == (3, 1, 1)
    assert stats["index"]["count"] == [45]
    assert set(stats[schema.ACTION_KEY]) >= {"min", "max", "mean", "std", "count", "q01", "q50", "q99"}
    tasks = pq.read_table(dataset_root / fmt.TASKS_PATH)
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert fmt.read_tasks(dataset_root / fmt.TASKS_PATH) == ["task 0", "task 1"]


def test_stats_aggregate_to_the_whole(dataset_root: Path, episodes: list[Episode]) -> None:
    stats = json.loads((dataset_root / fmt.STATS_PATH).read_text())
    everything = np.concatenate([e.extras["observation.environment_state"] for e in episodes])
    np.testing.assert_allclose(stats["observation.environment_state"]["mean"], everything.mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["observation.environment_state"]["std"], everything.std(0), atol=1e-6)
    np.testing.assert_allclose(stats["observation.environment_state"]["min"], everything.min(0), atol=1e-6)


def test_the_digest_tells_the_same_contents_from_changed_ones(tmp_path: Path, episodes: list[Episode]) -> None:
    first = digest(write_dataset(tmp_path / "a", episodes))
    assert digest(write_dataset(tmp_path / "b", episodes)) == first  # written again, elsewhere: the same
    state = episodes[1].extras["observation.environment_state"].copy()
    state[4, 0] += 1e-3
    extras = episodes[1].extras | {"observation.environment_state": state}
    nudged = [episodes[0], dataclasses.replace(episodes[1], extras=extras), episodes[2]]
    changed = digest(write_dataset(tmp_path / "c", nudged))
    assert changed["data"] != first["data"] and changed["videos"] == first["videos"]
    frames = episodes[2].images["wrist"].copy()
    frames[3] = 255 - frames[3]
    repainted = [*episodes[:2], dataclasses.replace(episodes[2], images={"wrist": frames})]
    changed = digest(write_dataset(tmp_path / "d", repainted))
    assert changed["data"] == first["data"] and changed["videos"] != first["videos"]
    with pytest.raises(DatasetError, match="does not exist"):
        digest(tmp_path / "never-written")  # a missing folder is an error, not the digest of nothing


def test_files_roll_over_when_full(tmp_path: Path) -> None:
    episodes = [make_episode(10, seed=k) for k in range(4)]
    root = write_dataset(tmp_path / "ds", episodes, data_file_size_mb=1e-6, video_file_size_mb=1e-6)
    assert len(list((root / "data").glob("*/*.parquet"))) == 4
    # The encoder's lookahead holds back the first frames, so videos roll over a little later.
    assert len(list((root / "videos" / "observation.images.wrist").glob("*/*.mp4"))) >= 2
    ds = EpisodeDataset(root)
    for k, episode in enumerate(episodes):
        assert np.abs(ds.image(k, 3).astype(float) - episode.images["wrist"][3]).mean() < CODEC_TOLERANCE
        np.testing.assert_allclose(ds.camera_poses(k), episode.camera_poses, atol=2e-6)


def test_frame_cache_returns_the_decoded_frames(dataset_root: Path, tmp_path: Path) -> None:
    plain = EpisodeDataset(dataset_root)
    cached = EpisodeDataset(dataset_root, frame_cache=True, cache_dir=tmp_path / "frames")
    for episode, frame in [(0, 0), (1, 7), (2, 17)]:
        np.testing.assert_array_equal(cached.image(episode, frame), plain.image(episode, frame))
    np.testing.assert_array_equal(cached.images(1), plain.images(1))
    np.testing.assert_array_equal(cached.goal_image(2), plain.goal_image(2))
    assert len(list((tmp_path / "frames").rglob("frames.npy"))) == 1
    EpisodeDataset(dataset_root, frame_cache=True, cache_dir=tmp_path / "frames")  # reused, not rebuilt
    assert len(list((tmp_path / "frames").rglob("frames.npy"))) == 1


def test_h264_videos_work_too(tmp_path: Path) -> None:
    from lmls.data.video import VideoSettings

    episode = make_episode(8)
    root = write_dataset(tmp_path / "ds", [episode], video=VideoSettings(codec="libx264", crf=18))
    info = json.loads((root / fmt.INFO_PATH).read_text())
    assert info["features"]["observation.images.wrist"]["info"]["video.codec"] == "h264"
    assert np.abs(EpisodeDataset(root).images(0).astype(float) - episode.images["wrist"]).mean() < CODEC_TOLERANCE


def test_goal_frame_and_unknown_labels(tmp_path: Path) -> None:
    episode = make_episode(10)
    episode.goal_frame_index = 6
    episode.gripper_labels = None
    episode.success = None
    ds = EpisodeDataset(write_dataset(tmp_path / "ds", [episode]))
    np.testing.assert_array_equal(ds.goal_image(0), ds.image(0, 6))
    assert (ds.gripper_labels(0) == -1).all()
    assert ds.success(0) is None


# --- Atomic writes and bad input ------------------------------------------------------------


def test_nothing_is_left_behind_when_writing_fails(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    bad = make_episode(6, seed=1)
    bad.camera_poses[3, 0, 0] = np.nan
    with pytest.raises(DatasetError, match="frame 3"), DatasetWriter(root, fps=10) as writer:
        writer.add_episode(make_episode(6))
        writer.add_episode(bad)
    assert not root.exists()
    assert list(tmp_path.iterdir()) == []


def test_existing_output_is_refused_unless_overwrite(dataset_root: Path, episodes: list[Episode]) -> None:
    with pytest.raises(DatasetError, match="already exists.*--overwrite"):
        DatasetWriter(dataset_root, fps=10)
    write_dataset(dataset_root, episodes[:1], overwrite=True)
    assert EpisodeDataset(dataset_root).num_episodes == 1


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda e: e.camera_poses.__setitem__((2, 0, 0), np.nan), "frame 2.*NaN"),
        (lambda e: e.camera_poses.__setitem__((4, slice(0, 3), 0), [2.0, 0.0, 0.0]), "frame 4.*orthonormal"),
        (lambda e: e.images.__setitem__("wrist", e.images["wrist"][:-1]), "inconsistent lengths"),
        (lambda e: e.extras.__setitem__("next.success", np.zeros(3, bool)), "inconsistent lengths"),
        (lambda e: setattr(e, "gripper_labels", np.full(e.length, 7)), "gripper_labels"),
        (lambda e: setattr(e, "goal_frame_index", 99), "goal_frame_index"),
    ],
)
def test_bad_episodes_are_refused_with_the_field_named(tmp_path: Path, mutate, message: str) -> None:
    episode = make_episode(8)
    mutate(episode)
    with pytest.raises(DatasetError, match=message), DatasetWriter(tmp_path / "ds", fps=10) as writer:
        writer.add_episode(episode)
    assert not (tmp_path / "ds").exists()


def test_episodes_with_another_schema_are_refused(tmp_path: Path) -> None:
    other = make_episode(8, size=(16, 16))
    with pytest.raises(DatasetError, match="cameras"), DatasetWriter(tmp_path / "ds", fps=10) as writer:
        writer.add_episode(make_episode(8))
        writer.add_episode(other)


def test_missing_files_are_named(dataset_root: Path) -> None:
    (dataset_root / "meta/info.json").unlink()
    with pytest.raises(DatasetError, match=r"info\.json: missing"):
        EpisodeDataset(dataset_root)
    with pytest.raises(DatasetError, match="does not exist"):
        EpisodeDataset(dataset_root.parent / "nowhere")


def test_missing_and_truncated_videos_are_named(dataset_root: Path) -> None:
    video = dataset_root / "videos/observation.images.wrist/chunk-000/file-000.mp4"
    data = video.read_bytes()
    video.write_bytes(data[: len(data) // 3])
    ds = EpisodeDataset(dataset_root)
    with pytest.raises(DatasetError, match=r"file-000\.mp4"):
        for episode in range(ds.num_episodes):
            ds.images(episode)
    video.unlink()
    with pytest.raises(DatasetError, match=r"file-000\.mp4: video file is missing"):
        EpisodeDataset(dataset_root).image(0, 0)


def test_inconsistent_counts_are_refused(dataset_root: Path) -> None:
    info = json.loads((dataset_root / fmt.INFO_PATH).read_text())
    info["total_frames"] += 1
    fmt.write_json(dataset_root / fmt.INFO_PATH, info)
    with pytest.raises(DatasetError, match="inconsistent lengths"):
        EpisodeDataset(dataset_root)


def edit_column(root: Path, key: str, width: int, edit: Callable[[np.ndarray], None]) -> None:
    """Rewrites one vector column of the dataset's data file on disk, as a corrupted file would have it."""
    path = root / "data/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    values = fmt.column_to_numpy(table.column(key), [width]).copy()
    edit(values)
    table = table.set_column(table.column_names.index(key), key, fmt.arrow_column(values, "float32", [width]))
    pq.write_table(table, path)


def test_actions_that_disagree_with_poses_are_refused(dataset_root: Path) -> None:
    edit_column(dataset_root, schema.ACTION_KEY, 12, lambda actions: actions.__setitem__((5, 3), actions[5, 3] + 0.01))
    with pytest.raises(DatasetError, match="frame index 5 disagrees with the camera poses"):
        EpisodeDataset(dataset_root)


def test_nan_pose_on_disk_is_refused(dataset_root: Path) -> None:
    edit_column(dataset_root, schema.POSE_KEY, 7, lambda poses: poses.__setitem__((14, 0), np.nan))
    with pytest.raises(DatasetError, match="frame 2 of episode 1 is NaN"):
        EpisodeDataset(dataset_root)


def test_older_lerobot_versions_are_refused(dataset_root: Path) -> None:
    info = json.loads((dataset_root / fmt.INFO_PATH).read_text())
    info["codebase_version"] = "v2.1"
    fmt.write_json(dataset_root / fmt.INFO_PATH, info)
    with pytest.raises(DatasetError, match="v2.1.*convert"):
        EpisodeDataset(dataset_root)


def test_a_lerobot_dataset_without_poses_is_pointed_at_import(dataset_root: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy"
    shutil.copytree(dataset_root, copy)
    info = json.loads((copy / fmt.INFO_PATH).read_text())
    del info["features"][schema.POSE_KEY]
    fmt.write_json(copy / fmt.INFO_PATH, info)
    with pytest.raises(DatasetError, match="lmls import lerobot"):
        EpisodeDataset(copy)


def _stall_at(monkeypatch: pytest.MonkeyPatch, frame: int, times: int = 1) -> threading.Event:
    """Makes the next `times` encoders block forever (a deadlocked encoder) on their `frame`-th frame; returns
    the event that releases them (set it when the test ends)."""
    from lmls.data import video

    release, stalled, real = threading.Event(), [], video.VideoEncoder._encode

    def encode(self: video.VideoEncoder, image: np.ndarray | None) -> None:
        if image is not None and self.frames_written == frame and len(stalled) < times and self not in stalled:
            stalled.append(self)
            release.wait()
            return
        real(self, image)

    monkeypatch.setattr(video.VideoEncoder, "_encode", encode)
    monkeypatch.setattr(video, "ENCODER_STALL_S", 0.5)
    return release


def test_a_stalled_encoder_raises_instead_of_hanging_and_nothing_is_left(
    tmp_path: Path, episodes: list[Episode], monkeypatch: pytest.MonkeyPatch
) -> None:
    from lmls.data.video import EncoderStalled

    release = _stall_at(monkeypatch, frame=3)
    out = tmp_path / "ds"
    started = time.perf_counter()
    try:
        with pytest.raises(EncoderStalled, match="made no progress for 0.5 s"):
            write_dataset(out, episodes)
    finally:
        release.set()
    assert time.perf_counter() - started < 10  # given up on after the limit, not waited for
    assert not out.exists() and list(tmp_path.iterdir()) == []  # the partial dataset is gone
    write_dataset(out, episodes)  # a new encoder after an abandoned one works
    assert EpisodeDataset(out).num_episodes == len(episodes)
