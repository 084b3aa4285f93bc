"""Importers on small fixtures: the authors' pickles, frames + pose CSV, LeRobot datasets."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from lmls import geometry
from lmls.data.dataset import EpisodeDataset
from lmls.errors import GeometryError, SourceError
from lmls.sources.import_common import OutputConfig
from lmls.sources.import_frames import ImportFramesConfig, read_pose_csv
from lmls.sources.import_frames import run as run_frames
from lmls.sources.import_lerobot import ImportLeRobotConfig, PoseLayout, decode_pose_rows
from lmls.sources.import_lerobot import run as run_lerobot
from lmls.sources.import_official import ImportOfficialConfig
from lmls.sources.import_official import run as run_official
from lmls.sources.importers import IMPORTERS

FIXTURES = Path(__file__).parent / "fixtures"


def bgr_frame(t: int, height: int = 24, width: int = 32) -> np.ndarray:
    """A BGR image: blue 200, green encodes t, red 30 (so a channel swap is caught)."""
    image = np.zeros((height, width, 3), np.uint8)
    image[..., 0] = 200
    image[..., 1] = 10 * t % 250
    image[..., 2] = 30
    return image


def trajectory(times: np.ndarray) -> np.ndarray:
    """A smooth camera path: a circle in x-y with a slow turn about z."""
    rotation = np.stack([geometry.quat_to_matrix([0, 0, math.sin(0.2 * t), math.cos(0.2 * t)], "xyzw") for t in times])
    position = np.stack([0.1 * np.cos(times), 0.1 * np.sin(times), 0.02 * times], axis=-1)
    return geometry.make_transform(rotation, position)


# --- The authors' per-frame pickles ---------------------------------------------------------


def write_official_demo(folder: Path, length: int, image_key: str, close_at: int | None) -> np.ndarray:
    folder.mkdir(parents=True)
    poses = trajectory(np.arange(length) * 0.1)
    for t in range(length):
        position, quat = geometry.pose_to_position_quat(poses[t], "xyzw")
        image = bgr_frame(t)
        record = {"p": position, "r": quat, "d": np.zeros(image.shape[:2], np.uint16)}
        record[image_key] = cv2.imencode(".png", image)[1].tobytes() if image_key == "bgr_enc" else image
        (folder / f"{t}.pkl").write_bytes(pickle.dumps(record))
    if close_at is not None:
        (folder / "gripper.csv").write_text(f"close_frame\n{close_at}\n")
    return poses


def test_official_pickles_import_with_trust(tmp_path: Path) -> None:
    truth = {
        "demo_0": write_official_demo(tmp_path / "src" / "demo_0", 12, "bgr_enc", close_at=5),
        "demo_1": write_official_demo(tmp_path / "src" / "demo_1", 11, "bgr", close_at=None),
        "demo_2": write_official_demo(tmp_path / "src" / "demo_2", 10, "rgb", close_at=3),
    }
    out = tmp_path / "out"
    run_official(ImportOfficialConfig(source=tmp_path / "src", trust_pickle=True, output=OutputConfig(out=out)))
    ds = EpisodeDataset(out)
    assert ds.num_episodes == 3
    for episode, (name, poses) in enumerate(truth.items()):
        assert ds.episode_info(episode)["name"] == name
        assert ds.episode_info(episode)["frames_with_depth_dropped"] == len(poses)
        # Frames are read in numeric order (10.pkl after 9.pkl), so the poses line up.
        np.testing.assert_allclose(ds.camera_poses(episode), poses, atol=1e-6)
        frame = ds.image(episode, 9).astype(float)
        np.testing.assert_allclose(frame.reshape(-1, 3).mean(0), [30, 90, 200], atol=4)  # BGR became RGB
    np.testing.assert_array_equal(ds.gripper_labels(0), (np.arange(12) >= 5).astype(int))
    assert (ds.gripper_labels(1) == -1).all()
    np.testing.assert_array_equal(ds.gripper_labels(2), (np.arange(10) >= 3).astype(int))


def test_official_pickles_are_not_opened_without_trust(tmp_path: Path) -> None:
    write_official_demo(tmp_path / "src" / "demo_0", 4, "bgr", close_at=None)
    marker = tmp_path / "src" / "demo_0" / "0.pkl"

    class Boom:
        def __reduce__(self):
            return (Path.touch, (tmp_path / "pwned",))

    marker.write_bytes(pickle.dumps({"p": Boom()}))
    config = ImportOfficialConfig(source=tmp_path / "src", output=OutputConfig(out=tmp_path / "out"))
    with pytest.raises(SourceError, match="--trust-pickle"):
        run_official(config)
    assert not (tmp_path / "pwned").exists()
    assert not (tmp_path / "out").exists()


def test_official_bad_pose_names_the_file(tmp_path: Path) -> None:
    write_official_demo(tmp_path / "src" / "demo_0", 4, "bgr", close_at=None)
    bad = tmp_path / "src" / "demo_0" / "2.pkl"
    bad.write_bytes(pickle.dumps({"p": [0, 0, np.nan], "r": [0, 0, 0, 1], "bgr": bgr_frame(2)}))
    config = ImportOfficialConfig(source=tmp_path / "src", trust_pickle=True, output=OutputConfig(out=tmp_path / "o"))
    with pytest.raises(SourceError, match=r"2\.pkl: bad pose.*NaN"):
        run_official(config)
    assert not (tmp_path / "o").exists()


# --- Frames + timestamped pose CSV ----------------------------------------------------------


def write_frames_episode(folder: Path, frame_times_ms: np.ndarray, header: str | None) -> None:
    folder.mkdir(parents=True)
    for k, t in enumerate(frame_times_ms):
        cv2.imwrite(str(folder / f"{int(t)}.png"), bgr_frame(k))
    pose_times = np.arange(frame_times_ms[0] - 50, frame_times_ms[-1] - 100, 5.0)  # 200 Hz; ends early
    poses = trajectory((pose_times - frame_times_ms[0]) / 1000.0)
    position, quat = geometry.pose_to_position_quat(poses, "wxyz")
    rows = np.concatenate([pose_times[:, None], position, quat], axis=1)
    lines = [header] if header else []
    lines += [",".join(f"{v:.9f}" for v in row) for row in rows]
    (folder / "poses.csv").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("header", ["timestamp,x,y,z,qw,qx,qy,qz", None])
def test_frames_with_pose_csv_are_interpolated(tmp_path: Path, header: str | None) -> None:
    times_ms = 1_700_000_000_000 + np.arange(20) * 33.0
    write_frames_episode(tmp_path / "ep0", times_ms, header)
    out = tmp_path / "out"
    run_frames(ImportFramesConfig(inputs=[tmp_path / "ep0"], quat_order="wxyz", output=OutputConfig(out=out)))
    ds = EpisodeDataset(out)
    kept = times_ms[times_ms < times_ms[-1] - 105]  # frames after the last pose (at -105 ms) are dropped
    assert ds.episode_length(0) == len(kept)
    assert ds.episode_info(0)["frames_dropped"] == len(times_ms) - len(kept)
    np.testing.assert_allclose(ds.camera_poses(0), trajectory((kept - times_ms[0]) / 1000.0), atol=2e-4)
    np.testing.assert_allclose(ds.feature(0, "capture_timestamp"), (kept - kept[0]) / 1000.0, atol=1e-5)
    assert ds.reader.fps == 30
    np.testing.assert_allclose(ds.image(0, 2).reshape(-1, 3).mean(0), [30, 20, 200], atol=4)


def test_opengl_poses_are_converted(tmp_path: Path) -> None:
    times_ms = 1_700_000_000_000 + np.arange(8) * 33.0
    write_frames_episode(tmp_path / "ep0", times_ms, "t,x,y,z,qw,qx,qy,qz")
    run_frames(
        ImportFramesConfig(
            inputs=[tmp_path / "ep0"],
            pose_convention=geometry.CameraConvention.OPENGL,
            output=OutputConfig(out=tmp_path / "out"),
        )
    )
    poses = EpisodeDataset(tmp_path / "out").camera_poses(0)
    kept = times_ms[times_ms < times_ms[-1] - 105]
    expected = geometry.opengl_to_opencv_camera(trajectory((kept - times_ms[0]) / 1000.0))
    np.testing.assert_allclose(poses, expected, atol=2e-4)


def test_pose_csv_errors_name_the_file_and_row(tmp_path: Path) -> None:
    path = tmp_path / "poses.csv"
    path.write_text("t,x,y,z,qx,qy,qz,qw\n0,0,0,0,0,0,0,1\n1,0,nan,0,0,0,0,1\n")
    with pytest.raises(SourceError, match=r"poses\.csv: row 2 has NaN"):
        read_pose_csv(path)
    path.write_text("t,x,y,qx,qy,qz,qw\n0,0,0,0,0,0,1\n")
    with pytest.raises(SourceError, match=r"poses\.csv: no column for z"):
        read_pose_csv(path)
    with pytest.raises(SourceError, match="missing"):
        read_pose_csv(tmp_path / "absent.csv")


def test_a_quaternion_off_unit_norm_is_refused_beyond_one_percent_and_normalised_within(tmp_path: Path) -> None:
    """Rows are named in the file's order (before sorting by time); a norm of 1.7 is not a rounding error."""
    path = tmp_path / "poses.csv"
    scaled = 1.7 * np.array([0.0, 0.0, np.sin(0.2), np.cos(0.2)])
    path.write_text("t,x,y,z,qx,qy,qz,qw\n1,0,0,0,0,0,0,1\n0,0,0,0," + ",".join(map(str, scaled)) + "\n")
    with pytest.raises(SourceError, match=r"poses\.csv: row 2: its quaternion has norm 1\.7, not 1 within 0\.01"):
        read_pose_csv(path)
    path.write_text("t,x,y,z,qx,qy,qz,qw\n0,0,0,0,0,0,0,1.004\n1,0,0,0,0,0,0,0.996\n")
    _, poses, _ = read_pose_csv(path)
    np.testing.assert_allclose(poses[:, :3, :3], np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-12)
    with pytest.raises(GeometryError, match=r"frame 3: its quaternion has norm 0\.5.*\(2 such rows\)"):
        decode_pose_rows(np.array([[0, 0, 0, 0, 0, 0, 1]] * 3 + [[0, 0, 0, 0, 0, 0, 0.5]] * 2), PoseLayout.XYZ_XYZW)


def test_frames_without_times_need_fps(tmp_path: Path) -> None:
    folder = tmp_path / "ep0"
    write_frames_episode(folder, 1000.0 + np.arange(6) * 33.0, "t,x,y,z,qw,qx,qy,qz")
    for k, image in enumerate(sorted(folder.glob("*.png"))):
        image.rename(folder / f"frame_{k:03d}.png")
    with pytest.raises(SourceError, match="--fps"):
        run_frames(ImportFramesConfig(inputs=[folder], output=OutputConfig(out=tmp_path / "out")))
    run_frames(ImportFramesConfig(inputs=[folder], fps=30, time_unit="ms", output=OutputConfig(out=tmp_path / "out")))
    assert EpisodeDataset(tmp_path / "out").episode_length(0) >= 2


# --- LeRobot datasets -----------------------------------------------------------------------


def test_reads_a_dataset_lerobot_wrote() -> None:
    from lmls.data.lerobot_reader import LeRobotReader

    reader = LeRobotReader(FIXTURES / "lerobot_written")
    assert reader.info["features"]["observation.images.wrist"]["info"]["video.codec"] == "av1"
    assert reader.num_episodes == 2 and list(reader.lengths) == [12, 9]
    assert reader.tasks == ["push the puck"]
    for episode, start in ((0, 0), (1, 12)):
        frames = reader.episode_frames(episode, "observation.images.wrist")
        expected = (9 * (start + np.arange(len(frames)))) % 256
        np.testing.assert_allclose(frames.reshape(len(frames), -1).mean(1), expected, atol=3)
        np.testing.assert_allclose(reader.frame(episode, 4, "observation.images.wrist").mean(), expected[4], atol=3)


def test_import_lerobot_dataset_with_pose_columns(tmp_path: Path) -> None:
    out = tmp_path / "out"
    run_lerobot(
        ImportLeRobotConfig(
            source=FIXTURES / "lerobot_written",
            pose_key="observation.state",
            pose_layout=PoseLayout.XYZ_XYZW,
            gripper_key="observation.state",
            gripper_index=7,
            output=OutputConfig(out=out),
        )
    )
    ds = EpisodeDataset(out)
    assert ds.num_episodes == 2 and ds.task(1) == "push the puck"
    t = np.arange(9)
    np.testing.assert_allclose(ds.camera_poses(1)[:, :3, 3], np.stack([0.01 * t, 0.002 * t, 0 * t], 1), atol=1e-6)
    angles = geometry.rotation_angle(ds.motions(1))
    np.testing.assert_allclose(angles, 0.05, atol=1e-5)
    np.testing.assert_array_equal(ds.gripper_labels(0), (np.arange(12) >= 6).astype(int))
    np.testing.assert_allclose(ds.image(1, 0).mean(), 9 * 12 % 256, atol=3)


def test_import_lerobot_round_trips_an_lmls_dataset(tmp_path: Path, dataset_root: Path) -> None:
    run_lerobot(
        ImportLeRobotConfig(
            source=dataset_root,
            pose_key="observation.camera_pose",
            episodes=[2, 0],
            output=OutputConfig(out=tmp_path / "out", image_size=(16, 24)),
        )
    )
    original, imported = EpisodeDataset(dataset_root), EpisodeDataset(tmp_path / "out")
    assert imported.num_episodes == 2 and imported.image_shape == (16, 24, 3)
    np.testing.assert_allclose(imported.camera_poses(0), original.camera_poses(2), atol=1e-6)


def test_import_lerobot_errors_list_what_exists(tmp_path: Path) -> None:
    source = FIXTURES / "lerobot_written"
    with pytest.raises(SourceError, match="no camera 'observation.images.top'; available: observation.images.wrist"):
        run_lerobot(
            ImportLeRobotConfig(source=source, camera="observation.images.top", output=OutputConfig(out=tmp_path / "o"))
        )
    with pytest.raises(SourceError, match="no feature 'observation.pose'; available: observation.state"):
        run_lerobot(
            ImportLeRobotConfig(source=source, pose_key="observation.pose", output=OutputConfig(out=tmp_path / "o"))
        )
    with pytest.raises(SourceError, match="needs 12"):
        run_lerobot(
            ImportLeRobotConfig(source=source, pose_layout=PoseLayout.MATRIX12, output=OutputConfig(out=tmp_path / "o"))
        )
    assert not (tmp_path / "o").exists()


def test_every_import_format_is_registered() -> None:
    assert IMPORTERS.names() == ["official", "frames", "lerobot"]
