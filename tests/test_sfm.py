"""`lmls sfm` on rendered MuJoCo videos of a textured scene with known camera poses."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from lmls import geometry as g
from lmls.cli import main
from lmls.data.dataset import EpisodeDataset
from lmls.errors import ConfigError, SourceError
from lmls.sources.import_common import OutputConfig
from lmls.sources.sfm import MissingFrames, SfmConfig, fill_missing_poses, run_sfm

HEIGHT, WIDTH, FOVY_DEG = 240, 320, 60.0
BOARD = (6, 4, 0.05)
"""Inner corners per row, per column, square size in metres of the target on the floor."""
FAST = {"max_features": 1024, "overlap": 5, "use_upsampled_octave": False, "threads": 2}
"""SfM options that keep a test run to seconds (320x240 frames)."""


# --- The synthetic scene ---------------------------------------------------------------------


def _blob_texture(path: Path, seed: int, size: int = 512) -> None:
    """Smooth colour noise under random discs and squares: features at many scales."""
    import cv2

    rng = np.random.default_rng(seed)
    image = cv2.resize(rng.integers(0, 256, (size // 8, size // 8, 3), dtype=np.uint8), (size, size))
    for _ in range(300):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y, radius = (int(v) for v in (*rng.integers(0, size, 2), rng.integers(3, 25)))
        if rng.random() < 0.5:
            cv2.circle(image, (x, y), radius, colour, -1)
        else:
            cv2.rectangle(image, (x, y), (x + radius, y + radius), colour, -1)
    cv2.imwrite(str(path), image)


def _board_texture(path: Path, cols: int, rows: int, pixels: int = 40) -> None:
    """(cols + 1) x (rows + 1) squares with a one-square white margin."""
    import cv2

    image = np.full(((rows + 3) * pixels, (cols + 3) * pixels, 3), 255, np.uint8)
    for i in range(rows + 1):
        for j in range(cols + 1):
            if (i + j) % 2 == 0:
                image[(i + 1) * pixels : (i + 2) * pixels, (j + 1) * pixels : (j + 2) * pixels] = 0
    cv2.imwrite(str(path), image)


def scene_xml(folder: Path, textured: bool = True) -> str:
    """A floor, three walls and boxes with blob textures and a checkerboard on the floor."""
    folder.mkdir(parents=True, exist_ok=True)
    for k in range(4):
        _blob_texture(folder / f"tex{k}.png", k)
    cols, rows, square = BOARD
    _board_texture(folder / "board.png", cols, rows)
    textures = "".join(f'<texture name="t{k}" type="2d" file="{folder}/tex{k}.png"/>' for k in range(4))
    materials = "".join(
        f'<material name="m{k}" texture="t{k}" texrepeat="{1 + (k == 0)} {1 + (k == 0)}"/>' for k in range(4)
    )
    if not textured:
        materials = "".join(f'<material name="m{k}" rgba="0.5 0.5 0.5 1"/>' for k in range(4))
    board = (
        ""
        if not textured
        else (
            f'<geom type="plane" size="{(cols + 3) * square / 2} {(rows + 3) * square / 2} 0.1" pos="0 0 0.002" '
            'material="board"/>'
        )
    )
    return f"""
<mujoco>
  <visual><global offwidth="640" offheight="480"/><headlight ambient="0.6 0.6 0.6" diffuse="0.4 0.4 0.4"/></visual>
  <asset>{textures}<texture name="board" type="2d" file="{folder}/board.png"/>{materials}
    <material name="board" texture="board" texrepeat="1 1"/></asset>
  <worldbody>
    <geom type="plane" size="1 1 0.1" material="m0"/>{board}
    <geom type="plane" size="1 0.5 0.1" pos="-0.8 0 0.5" euler="0 90 0" material="m1"/>
    <geom type="plane" size="1 0.5 0.1" pos="0 0.9 0.5" euler="90 0 0" material="m3"/>
    <geom type="plane" size="1 0.5 0.1" pos="0 -0.9 0.5" euler="-90 0 0" material="m2"/>
    <geom type="box" size="0.08 0.08 0.08" pos="0.1 0.35 0.08" material="m2"/>
    <geom type="box" size="0.1 0.06 0.12" pos="-0.25 -0.35 0.12" material="m3"/>
    <geom type="box" size="0.06 0.1 0.05" pos="-0.3 0.3 0.05" material="m2"/>
    <camera name="wrist" pos="0 0 1" fovy="{FOVY_DEG}"/>
  </worldbody>
</mujoco>"""


def _look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """transform_camera_to_world, OpenCV convention, of a camera at `position` looking at `target`."""
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return g.make_transform(np.stack([right, np.cross(forward, right), forward], axis=-1), position)


def orbit(frames: int) -> np.ndarray:
    """(frames, 4, 4) poses on an 80-degree arc 0.5 m from the board, bobbing 8 cm, gaze wandering 5 cm."""
    s = np.linspace(0.0, 1.0, frames)
    theta = np.deg2rad(-40.0 + 80.0 * s)
    positions = np.stack([0.5 * np.cos(theta), 0.5 * np.sin(theta), 0.55 + 0.08 * np.sin(np.pi * s)], axis=-1)
    targets = np.stack([0.05 * np.sin(2 * np.pi * s), 0.05 * np.cos(2 * np.pi * s), 0 * s], axis=-1)
    return np.stack([_look_at(p, t) for p, t in zip(positions, targets, strict=True)])


def render_orbit(folder: Path, frames: int, textured: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """((frames, H, W, 3) uint8 RGB, (frames, 4, 4) true transform_camera_to_world in OpenCV convention)."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(scene_xml(folder, textured))
    data = mujoco.MjData(model)
    images, truth = [], []
    with mujoco.Renderer(model, HEIGHT, WIDTH) as renderer:
        for pose in g.opengl_to_opencv_camera(orbit(frames)):  # MuJoCo cameras look along -z
            model.cam_pos[0], model.cam_quat[0] = pose[:3, 3], g.matrix_to_quat(pose[:3, :3], "wxyz")
            mujoco.mj_forward(model, data)
            camera = g.make_transform(data.cam_xmat[0].reshape(3, 3), data.cam_xpos[0])
            truth.append(g.opengl_to_opencv_camera(camera))
            renderer.update_scene(data, camera=0)
            images.append(renderer.render().copy())
    return np.stack(images), np.stack(truth)


def true_intrinsics() -> tuple[float, float, float, float]:
    focal = HEIGHT / 2 / np.tan(np.deg2rad(FOVY_DEG) / 2)
    return focal, focal, WIDTH / 2, HEIGHT / 2


def write_video(path: Path, frames: np.ndarray, fps: int = 20) -> Path:
    import av

    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        stream.options = {"crf": "12"}
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())
    return path


def write_folder(folder: Path, frames: np.ndarray) -> Path:
    import cv2

    folder.mkdir(parents=True)
    for k, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"frame{k}.png"), frame[..., ::-1])
    return folder


def pose_errors(estimated: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Scale error of a similarity fit, translation error (cm) after a rigid fit of the camera
    centres, and rotation error (degrees) of each frame's rotation relative to the first."""
    scale, _ = g.compute_similarity_alignment(estimated[:, :3, 3], truth[:, :3, 3])
    _, rigid = g.compute_similarity_alignment(estimated[:, :3, 3], truth[:, :3, 3], use_scale=False)
    translation = 100 * np.linalg.norm(g.apply_similarity(estimated, 1.0, rigid)[:, :3, 3] - truth[:, :3, 3], axis=1)
    rotation_est, rotation_true = g.relative_transform(estimated[0], estimated), g.relative_transform(truth[0], truth)
    rotation = np.rad2deg(g.rotation_angle(g.relative_transform(rotation_est, rotation_true)))
    return {
        "scale_error": abs(scale - 1.0),
        "translation_rmse_cm": float(np.sqrt(np.mean(translation**2))),
        "translation_max_cm": float(translation.max()),
        "rotation_mean_deg": float(rotation.mean()),
        "rotation_max_deg": float(rotation.max()),
    }


# --- End to end ------------------------------------------------------------------------------


def test_video_with_known_distance_gives_metric_poses(tmp_path: Path) -> None:
    frames, truth = render_orbit(tmp_path / "scene", 36)
    video = write_video(tmp_path / "orbit.mp4", frames)
    metres = float(np.linalg.norm(truth[0, :3, 3] - truth[35, :3, 3]))
    out = tmp_path / "ds"
    config = SfmConfig([video], known_distance=(0, 35, metres), output=OutputConfig(out=out, task="orbit"), **FAST)
    result = run_sfm(config)
    report = result.videos[0]
    assert (report.registered_frames, report.total_frames, report.scale_method) == (36, 36, "known-distance")
    assert report.reprojection_error < 1.0
    with EpisodeDataset(out) as ds:
        poses, info = ds.camera_poses(0), ds.episode_info(0)
        assert (ds.gripper_labels(0) == -1).all()
    errors = pose_errors(poses, truth)
    print("known distance, video:", errors)
    assert errors["scale_error"] < 0.02  # metric: a similarity fit finds almost no scale left
    assert errors["translation_rmse_cm"] < 0.5  # the arc spans 64 cm
    assert errors["rotation_max_deg"] < 1.0
    assert info["sfm"]["scale"] == pytest.approx(report.scale)
    assert info["missing_frames"] == "interpolate"


def test_frames_with_board_scale_and_blank_frames_interpolated(tmp_path: Path) -> None:
    frames, truth = render_orbit(tmp_path / "scene", 36)
    frames[[17, 18]] = 128  # two flat grey frames: nothing to register
    folder = write_folder(tmp_path / "frames", frames)
    out = tmp_path / "ds"
    config = SfmConfig(
        [folder], board=BOARD, intrinsics=true_intrinsics(), board_max_frames=12, output=OutputConfig(out=out), **FAST
    )
    report = run_sfm(config).videos[0]
    assert (report.registered_frames, report.interpolated, report.dropped) == (34, [17, 18], [])
    assert report.scale_method == "board" and report.scale_spread is not None and report.scale_spread < 0.03
    with EpisodeDataset(out) as ds:
        poses = ds.camera_poses(0)
        assert ds.episode_info(0)["sfm"]["interpolated"] == [17, 18]
    errors = pose_errors(poses, truth)
    print("board, frames:", errors, "scale spread", report.scale_spread)
    assert errors["scale_error"] < 0.03
    assert errors["translation_rmse_cm"] < 0.5
    assert errors["rotation_max_deg"] < 1.0


# --- Bad inputs ------------------------------------------------------------------------------


def test_textureless_video_is_refused_and_nothing_is_written(tmp_path: Path) -> None:
    frames, _ = render_orbit(tmp_path / "scene", 12, textured=False)
    folder = write_folder(tmp_path / "flat", frames)
    out = tmp_path / "ds"
    with pytest.raises(SourceError, match=r"flat: too little texture: \d+ SIFT features per frame"):
        run_sfm(SfmConfig([folder], allow_unscaled=True, output=OutputConfig(out=out), **FAST))
    grey = write_video(tmp_path / "grey.mp4", np.full((10, HEIGHT, WIDTH, 3), 128, np.uint8))
    with pytest.raises(SourceError, match=r"grey.mp4: too little texture: 0 SIFT features per frame"):
        run_sfm(SfmConfig([grey], allow_unscaled=True, output=OutputConfig(out=out), **FAST))
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".ds")]


def test_missing_input_and_too_few_frames_are_refused(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="nope.mp4: no such file or folder"):
        run_sfm(SfmConfig([tmp_path / "nope.mp4"], allow_unscaled=True, output=OutputConfig(out=tmp_path / "a")))
    short = write_video(tmp_path / "short.mp4", np.full((6, 32, 48, 3), 90, np.uint8))
    with pytest.raises(SourceError, match=r"short.mp4: 3 frames after every=2, SfM needs at least 8"):
        run_sfm(SfmConfig([short], every=2, allow_unscaled=True, output=OutputConfig(out=tmp_path / "b")))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({}, "only known up to scale"),
        ({"board": (5, 5, 0.03)}, "square board"),
        ({"known_distance": (0, 3, 0.5), "every": 2}, "multiples of every=2"),
        ({"known_distance": (0, 0, 0.5)}, "two different frames"),
        ({"known_distance": (0, 2, 0.5), "board": BOARD}, "not both"),
        ({"allow_unscaled": True, "min_registered_fraction": 0.0}, "min_registered_fraction"),
    ],
)
def test_config_rejects_bad_values(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        SfmConfig([Path("video.mp4")], **changes)  # type: ignore[arg-type]


def test_cli_reports_a_missing_scale(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sfm", "video.mp4"]) == 2
    assert "--known-distance I J METRES" in capsys.readouterr().err


# --- Frames that do not register -------------------------------------------------------------


def test_fill_missing_poses_interpolates_inside_and_drops_the_ends() -> None:
    truth = orbit(10)
    registered = {k: truth[k] for k in (2, 3, 5, 8)}
    kept, poses, interpolated, dropped = fill_missing_poses(10, registered, MissingFrames.INTERPOLATE)
    np.testing.assert_array_equal(kept, np.arange(2, 9))
    assert (interpolated, dropped) == ([4, 6, 7], [0, 1, 9])
    np.testing.assert_allclose(poses[[0, 1, 3, 6]], truth[[2, 3, 5, 8]], atol=1e-12)
    expected = g.interpolate_poses(np.array([5.0, 8.0]), truth[[5, 8]], np.array([6.0, 7.0]))
    np.testing.assert_allclose(poses[[4, 5]], expected, atol=1e-12)
    assert np.linalg.norm(poses[2, :3, 3] - truth[4, :3, 3]) < 0.02  # the orbit is smooth
    kept, poses, interpolated, dropped = fill_missing_poses(10, registered, "drop")
    np.testing.assert_array_equal(kept, [2, 3, 5, 8])
    assert (interpolated, dropped) == ([], [0, 1, 4, 6, 7, 9])
    np.testing.assert_allclose(poses, truth[[2, 3, 5, 8]])
    with pytest.raises(SourceError, match="only 1 of 10 frames registered"):
        fill_missing_poses(10, {4: truth[4]}, "interpolate")
