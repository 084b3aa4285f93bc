"""The simulated wrist camera: what it sees is an option, so its effect can be measured.

Whether Meta-World's default gripper view lets a goal image identify the goal
depends on the task, so the camera's mount offset, pitch, field of view and the
table's texture are configurable here.
"""

from __future__ import annotations

import dataclasses
import enum
import os
from dataclasses import dataclass

import numpy as np

from lmls import geometry
from lmls.errors import ConfigError, SourceError

__all__ = [
    "SimCameraConfig",
    "TableTexture",
    "apply_camera_config",
    "load_triton_before_mesa",
    "make_renderer",
    "render_displaced",
    "table_texture_image",
]


class TableTexture(str, enum.Enum):
    """How the table top looks."""

    WOOD = "wood"
    """Meta-World's wood texture (the default)."""
    PLAIN = "plain"
    """A uniform grey table: no texture cue at all."""
    GRID = "grid"
    """A two-colour checkerboard with 4 cm squares: strong cues of position and motion."""


@dataclass(frozen=True)
class SimCameraConfig:
    """The simulated wrist camera (Meta-World's `gripperPOV`, which rides on the hand
    with a fixed, downward-looking orientation)."""

    image_size: int = 224
    """Rendered image height and width, pixels (store e.g. 240 to random-crop 224 later)."""
    fov: float = 90.0
    """Vertical field of view, degrees (Meta-World's gripperPOV has 90)."""
    mount_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Camera shift from the stock mount, metres, world frame (x right, y away from the robot, z up)."""
    tilt: float = 0.0
    """Pitch forward (away from the robot) from the stock, almost straight-down view, degrees: a camera
    that looks along the gripper, as the paper's sat above its grabber, sees the scene ahead (e.g. the goal)."""
    table_texture: TableTexture = TableTexture.WOOD
    """Table top appearance."""
    shadows: bool = False
    """Render shadows, anti-aliasing and the floor's reflection (about 10x slower off-screen; off by default).
    MuJoCo draws the whole scene a second time for a reflective floor; the wrist camera does not see
    Meta-World's floor, so leaving the reflection out changes no pixel of its images."""

    def __post_init__(self) -> None:
        if not 16 <= self.image_size <= 1024 or self.image_size % 2:
            raise ConfigError(f"image_size must be even and in [16, 1024] pixels, got {self.image_size}")
        if not 10.0 <= self.fov <= 170.0:
            raise ConfigError(f"fov must be in [10, 170] degrees, got {self.fov}")
        if len(self.mount_offset) != 3 or max(abs(v) for v in self.mount_offset) > 0.5:
            raise ConfigError(f"mount_offset must be 3 numbers within +-0.5 m, got {self.mount_offset}")
        if not -80.0 <= self.tilt <= 80.0:
            raise ConfigError(f"tilt must be in [-80, 80] degrees, got {self.tilt}")
        object.__setattr__(self, "table_texture", TableTexture(self.table_texture))

    @classmethod
    def from_record(cls, record: dict) -> SimCameraConfig:
        """The camera a dataset recorded (its saved config's `camera`); options it predates keep their defaults."""
        values = {f.name: record[f.name] for f in dataclasses.fields(cls) if f.name in record}
        if "mount_offset" in values:
            values["mount_offset"] = tuple(values["mount_offset"])
        return cls(**values)


def table_texture_image(kind: TableTexture, height: int, width: int, channels: int) -> np.ndarray | None:
    """Texture pixels (height, width, channels) uint8 for `kind`, or None to keep the model's."""
    if kind is TableTexture.WOOD:
        return None
    if kind is TableTexture.PLAIN:
        return np.full((height, width, channels), 150, np.uint8)
    # Meta-World maps the 0.8 m table top onto one face of the cube texture: 20 squares
    # across a face are 4 cm squares on the table.
    face = width
    rows, cols = np.mgrid[:height, :width]
    square = max(face // 20, 1)
    light = ((rows % face) // square + cols // square) % 2 == 0
    image = np.empty((height, width, channels), np.uint8)
    image[...] = np.array([70, 95, 150, 255][:channels], np.uint8)
    image[light] = np.array([205, 205, 195, 255][:channels], np.uint8)
    return image


def apply_camera_config(model, camera_id: int, config: SimCameraConfig) -> None:
    """Edits a MuJoCo model in place before its first render: camera mount and field of
    view, table texture, and (unless `shadows`) the cheap lighting that makes software
    rendering fast."""
    model.cam_pos0[camera_id] = model.cam_pos0[camera_id] + np.asarray(config.mount_offset)
    model.cam_fovy[camera_id] = config.fov
    if config.tilt:
        model.cam_mat0[camera_id] = tilted_orientation(model.cam_mat0[camera_id].reshape(3, 3), config.tilt).ravel()
    if not config.shadows:
        model.light_castshadow[:] = 0
        model.vis.quality.offsamples = 0
    texture_id = _table_texture_id(model)
    if texture_id is None:
        return
    height, width, channels = (
        int(model.tex_height[texture_id]),
        int(model.tex_width[texture_id]),
        int(model.tex_nchannel[texture_id]),
    )
    pixels = table_texture_image(config.table_texture, height, width, channels)
    if pixels is not None:
        start = int(model.tex_adr[texture_id])
        model.tex_data[start : start + pixels.size] = pixels.reshape(-1)


def tilted_orientation(rotation: np.ndarray, tilt: float) -> np.ndarray:
    """A tracking camera's world orientation (3, 3) pitched `tilt` degrees about the world x axis, so that
    its view (its -z axis) turns towards +y, away from the robot."""
    pitch = geometry.from_rotation_vector(np.array([np.radians(tilt), 0.0, 0.0]))
    return geometry.compose(pitch, geometry.make_transform(rotation, np.zeros(3)))[:3, :3]


def _table_texture_id(model) -> int | None:
    import mujoco

    texture_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, "T_table")
    return None if texture_id < 0 else int(texture_id)


def load_triton_before_mesa() -> None:
    """Call before making a MuJoCo renderer. Mesa's software renderer (llvmpipe, behind EGL and
    OSMesa) and Triton (imported by torch/torchvision) each carry their own LLVM; loading Triton's
    after Mesa's crashes the process. Loading Triton first, when it is installed, keeps both working."""
    import importlib
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        importlib.import_module("triton")


def make_renderer(model, height: int, width: int, reflections: bool = True):
    """A MuJoCo off-screen renderer (Triton loaded first); SourceError saying how to install GL if none can be made.
    Without `reflections`, reflective planes are drawn as plain ones: MuJoCo skips the mirrored pass over the
    whole scene that each of them costs, which is most of a software-rendered frame's time."""
    import mujoco

    load_triton_before_mesa()
    try:
        renderer = mujoco.Renderer(model, height, width)
    except Exception as err:  # mujoco raises plain Exceptions when no GL context can be made
        raise SourceError(
            f"cannot render off-screen with MUJOCO_GL={os.environ.get('MUJOCO_GL')} ({err}); "
            "install libegl1 libgl1-mesa-dri (or libosmesa6 and set MUJOCO_GL=osmesa): `make gl`"
        ) from None
    if not reflections:
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0  # kept: update_scene leaves the flags be
    return renderer


def render_displaced(renderer, data, camera_id: int, offset: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 image from camera `camera_id` moved by `offset` (a (4, 4) motion in its own OpenCV frame),
    the scene unchanged: what a camera held slightly off the mounted one would see. The simulation's state is
    left as it was (only the camera's world pose is set for this render, then restored)."""
    pose = geometry.opengl_to_opencv_camera(
        geometry.make_transform(data.cam_xmat[camera_id].reshape(3, 3), data.cam_xpos[camera_id])
    )
    moved = geometry.opengl_to_opencv_camera(geometry.compose(pose, offset))  # the map is its own inverse
    position, orientation = data.cam_xpos[camera_id].copy(), data.cam_xmat[camera_id].copy()
    data.cam_xpos[camera_id] = moved[:3, 3]
    data.cam_xmat[camera_id] = moved[:3, :3].ravel()
    try:
        renderer.update_scene(data, camera=camera_id)
        return renderer.render().copy()
    finally:
        data.cam_xpos[camera_id], data.cam_xmat[camera_id] = position, orientation
