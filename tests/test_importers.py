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
    assert IMPORTERS.names() == ["official", "frames", "lerobot", "umi"]


# --- UMI replay buffers ---------------------------------------------------------------------------------------


def write_umi_buffer(
    path: Path,
    lengths: list[int],
    zipped: bool = True,
    drop: str | None = None,
    ends: list[int] | None = None,
    nan_at: int | None = None,
) -> dict:
    """A UMI replay buffer in UMI's exact layout (zarr v2; data/camera0_rgb chunked one JPEG-XL frame per chunk
    through imagecodecs' numcodecs codec, as UMI's 07_generate_replay_buffer.py writes it; tip poses, gripper
    widths and demo start/end poses as float32; meta/episode_ends). Returns the camera poses, frames and widths
    it encodes. `drop` leaves one array out; `ends` replaces meta/episode_ends; `nan_at` puts a NaN in the tip
    position of that frame."""
    import zarr
    from imagecodecs.numcodecs import Jpegxl

    from lmls.sources.import_umi import UMI_TIP_TO_CAMERA

    frames_total = sum(lengths)
    times = np.arange(frames_total, dtype=np.float64) * 0.1
    cameras = trajectory(times)
    tip_from_camera = np.linalg.inv(geometry.make_transform(np.eye(3), np.asarray(UMI_TIP_TO_CAMERA)))
    tips = geometry.compose(cameras, tip_from_camera)  # UMI: tip = camera @ T_camera_tip
    images = np.stack([cv2.cvtColor(bgr_frame(t, 32, 32), cv2.COLOR_BGR2RGB) for t in range(frames_total)])
    widths = (0.08 * (0.5 + 0.5 * np.cos(times))).astype(np.float32)  # opens and closes
    store = zarr.storage.ZipStore(path, mode="w") if zipped else zarr.storage.LocalStore(path)
    root = zarr.open_group(store, mode="w", zarr_format=2)
    data, meta = root.create_group("data"), root.create_group("meta")
    arrays = {
        "robot0_eef_pos": tips[:, :3, 3].astype(np.float32).copy(),
        "robot0_eef_rot_axis_angle": geometry.rotation_vector(tips).astype(np.float32),
        "robot0_gripper_width": widths[:, None],
        "robot0_demo_start_pose": np.zeros((frames_total, 6)),
        "robot0_demo_end_pose": np.zeros((frames_total, 6)),
    }
    if nan_at is not None:
        arrays["robot0_eef_pos"][nan_at, 1] = np.nan
    for name, values in arrays.items():
        if name != drop:
            data.create_array(name, data=values, chunks=values.shape)
    if drop != "camera0_rgb":
        rgb = data.create_array(
            "camera0_rgb",
            shape=images.shape,
            chunks=(1, *images.shape[1:]),
            dtype="uint8",
            compressors=Jpegxl(level=99, numthreads=1),
        )
        rgb[:] = images
    meta.create_array("episode_ends", data=np.asarray(ends or np.cumsum(lengths), np.int64))
    store.close()
    return {"cameras": cameras, "images": images, "widths": widths}


def test_a_umi_buffer_imports_with_camera_poses_actions_and_labels(tmp_path: Path) -> None:
    from lmls.sources.import_umi import ImportUmiConfig
    from lmls.sources.import_umi import run as run_umi

    made = write_umi_buffer(tmp_path / "cups.zarr.zip", [7, 9])
    out = OutputConfig(out=tmp_path / "out")
    run_umi(ImportUmiConfig(source=tmp_path / "cups.zarr.zip", closed_below=0.03, output=out))
    ds = EpisodeDataset(tmp_path / "out")
    assert ds.num_episodes == 2 and ds.fps == 60 and [ds.episode_length(k) for k in range(2)] == [7, 9]
    cameras = made["cameras"]
    for k, span in enumerate([slice(0, 7), slice(7, 16)]):
        # the camera, not the tip: tip @ T_tip_camera is the pose the buffer's tip poses were made from
        np.testing.assert_allclose(ds.camera_poses(k), cameras[span], atol=2e-6)
        expected = geometry.compose(geometry.inverse(cameras[span][:-1]), cameras[span][1:])
        np.testing.assert_allclose(ds.motions(k), expected, atol=2e-5)
        np.testing.assert_array_equal(ds.gripper_labels(k), (made["widths"][span] < 0.03).astype(np.int64))
        decoded = ds.images(k)  # JPEG-XL level 99 is lossless; the dataset's AV1 is not
        assert np.abs(decoded.astype(float) - made["images"][span]).mean() < 6
    default = OutputConfig(out=tmp_path / "midpoint")
    run_umi(ImportUmiConfig(source=tmp_path / "cups.zarr.zip", output=default))
    middle = (made["widths"].min() + made["widths"].max()) / 2
    labels = np.concatenate([EpisodeDataset(tmp_path / "midpoint").gripper_labels(k) for k in range(2)])
    np.testing.assert_array_equal(labels, (made["widths"] < middle).astype(np.int64))
    assert 0 < labels.sum() < len(labels)


def test_a_umi_zarr_folder_imports_as_its_zip_does(tmp_path: Path) -> None:
    from lmls.data.inspect import digest
    from lmls.sources.import_umi import ImportUmiConfig
    from lmls.sources.import_umi import run as run_umi

    write_umi_buffer(tmp_path / "a.zarr.zip", [5, 6])
    write_umi_buffer(tmp_path / "a.zarr", [5, 6], zipped=False)
    for name in ("a.zarr.zip", "a.zarr"):
        run_umi(ImportUmiConfig(source=tmp_path / name, output=OutputConfig(out=tmp_path / f"out-{name}")))
    assert digest(tmp_path / "out-a.zarr.zip") == digest(tmp_path / "out-a.zarr")


@pytest.mark.parametrize(
    ("drop", "camera", "message"),
    [
        ("robot0_gripper_width", "camera0", r"no data/robot0_gripper_width in the replay buffer; data/ holds"),
        ("camera0_rgb", "camera0", r"no data/camera0_rgb in the replay buffer"),
        (None, "camera1", r"no data/camera1_rgb in the replay buffer; data/ holds camera0_rgb, robot0_demo_end"),
    ],
)
def test_a_umi_buffer_missing_a_key_is_refused_naming_it(tmp_path: Path, drop, camera: str, message: str) -> None:
    from lmls.sources.import_umi import ImportUmiConfig
    from lmls.sources.import_umi import run as run_umi

    write_umi_buffer(tmp_path / "b.zarr.zip", [4], drop=drop)
    with pytest.raises(SourceError, match=message):
        run_umi(ImportUmiConfig(source=tmp_path / "b.zarr.zip", camera=camera, output=OutputConfig(out=tmp_path / "o")))
    assert not (tmp_path / "o").exists()


def test_lmls_import_umi_runs_from_the_command_line(tmp_path: Path, capsys) -> None:
    from lmls.cli import main

    write_umi_buffer(tmp_path / "c.zarr.zip", [4, 4])
    assert main(["import", "umi", str(tmp_path / "c.zarr.zip"), "--out", str(tmp_path / "o")]) == 0
    assert "imported 2 episodes (8 frames" in capsys.readouterr().out
    assert main(["import", "umi", str(tmp_path / "nothing.zarr.zip"), "--out", str(tmp_path / "p")]) == 1
    assert "no such UMI replay buffer" in capsys.readouterr().err


def test_lmls_import_umi_without_its_extra_names_it(tmp_path: Path, monkeypatch, capsys) -> None:
    import sys

    from lmls.cli import main

    write_umi_buffer(tmp_path / "d.zarr.zip", [3])
    monkeypatch.setitem(sys.modules, "zarr", None)  # as if zarr were not installed
    assert main(["import", "umi", str(tmp_path / "d.zarr.zip"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lmls import umi needs zarr and imagecodecs" in err[0] and "lmls[umi]" in err[0]
    assert not (tmp_path / "o").exists()
