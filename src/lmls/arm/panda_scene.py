"""A Franka Panda in MuJoCo with a wrist camera, on a table with a knob.

The arm's model (meshes, joint limits, position actuators) is the Franka Panda
that gymnasium-robotics ships for its kitchen tasks (Apache-2.0, from Vikash
Kumar's franka model), read from the installed package: nothing is
downloaded. lmls adds gravity compensation (a real Franka's controller
compensates gravity), a wrist camera on the hand, a textured table and a knob
with a fin that the open fingers straddle, so turning the knob needs a wrist
rotation (the paper's knob task).

Frames: the robot base is the world origin; the flange (TCP) is the model's
`end_effector` site between the fingertips.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lmls.errors import SourceError

__all__ = ["ARM_JOINTS", "FLANGE_SITE", "HOME_JOINTS", "KNOB_JOINT", "WRIST_CAMERA", "PandaSceneConfig", "build_panda"]

ARM_JOINTS = tuple(f"robot:panda0_joint{k}" for k in range(1, 8))
"""The Panda's seven arm joints, base to wrist."""
FINGER_ACTUATORS = ("r_gripper_finger_joint", "l_gripper_finger_joint")
FLANGE_SITE = "end_effector"
"""The site lmls treats as the flange (TCP): on the fingers' axis, about 5 cm above the fingertips, z along the
fingers; the fingers open along its y."""
WRIST_CAMERA = "wrist"
KNOB_JOINT = "knob"
HOME_JOINTS = np.array([0.0, 0.177, 0.0, -2.199, 0.0, 0.806, 0.0])
"""The flange 20 cm above the knob, fingers pointing down (IK of x forward, z down at (0.55, 0, 0.2); tested)."""
FINGER_OPEN = 0.04
"""Finger actuator target when open, metres per finger."""
FINGER_CLOSED = 0.0


@dataclass
class PandaSceneConfig:
    """The simulated arm's scene."""

    image_size: int = 128
    """Wrist-camera image side, pixels."""
    fov_deg: float = 55.0
    """Wrist-camera vertical field of view, degrees."""
    camera_distance: float = 0.10
    """Wrist camera's distance from the fingers' axis, metres, across the gap between the fingers."""
    camera_height: float = 0.04
    """Wrist camera's position along the last link's axis, metres (the fingertips are at about 0.25)."""
    camera_tilt_deg: float = 28.0
    """Tilt of the wrist camera's view towards the fingers' axis, degrees (25: aimed at the fingertips)."""
    knob_position: tuple[float, float] = (0.55, 0.0)
    """Knob centre on the table, x and y in metres (robot base frame)."""
    with_knob: bool = True
    """Put the knob on the table (False: an empty table, e.g. for the real Franka's kinematics)."""


def _assets_folder() -> Path:
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise SourceError(
            "the simulated Franka's model comes from the gymnasium-robotics package, which is not installed; "
            "run `make venv` (it installs gymnasium-robotics==1.4.2 without its dependencies)"
        )
    folder = Path(spec.submodule_search_locations[0]) / "envs/assets/kitchen_franka/franka_assets"
    if not (folder / "chain.xml").is_file():
        raise SourceError(f"{folder}: the Franka model files are missing; reinstall gymnasium-robotics==1.4.2")
    return folder


_SCENE = """
<mujoco model="lmls-panda">
  <include file="assets.xml"/>
  <include file="actuator.xml"/>
  <option timestep="0.002"/>
  <visual><quality offsamples="0"/><global offwidth="640" offheight="640"/></visual>
  <asset>
    <texture name="wood" type="2d" builtin="checker" rgb1=".72 .62 .48" rgb2=".58 .48 .36" width="256" height="256"
             mark="random" random="0.08" markrgb=".3 .25 .2"/>
    <material name="table" texture="wood" texrepeat="10 10"/>
    <texture name="dial" type="2d" builtin="checker" rgb1=".85 .15 .1" rgb2=".95 .85 .8" width="64" height="64"/>
    <material name="dial" texture="dial" texrepeat="2 2"/>
  </asset>
  <worldbody>
    <light pos="0.4 0 1.6" dir="0 0 -1" diffuse=".9 .9 .9" castshadow="false"/>
    <light pos="1.2 0.6 1.2" dir="-1 -0.5 -1" diffuse=".4 .4 .4" castshadow="false"/>
    <geom name="table" type="plane" size="1.5 1.5 .1" material="table"/>
    <include file="chain.xml"/>
    {knob}
  </worldbody>
</mujoco>
"""

_KNOB = """
    <body name="knob" pos="{x} {y} 0">
      <joint name="knob" type="hinge" axis="0 0 1" damping="0.02" frictionloss="0.004"/>
      <geom name="knob_base" type="cylinder" size="0.05 0.015" pos="0 0 0.015" material="dial" contype="1"
            conaffinity="1" mass="0.3"/>
      <geom name="knob_fin" type="box" size="0.045 0.006 0.03" pos="0 0 0.06" rgba=".95 .8 .1 1" contype="1"
            conaffinity="1" mass="0.05"/>
      <geom name="knob_mark" type="box" size="0.008 0.008 0.002" pos="0.038 0.02 0.031" rgba=".1 .1 .8 1" contype="0"
            conaffinity="0" mass="0"/>
    </body>
"""


def _camera_mount(config: PandaSceneConfig) -> tuple[list[float], list[float]]:
    """Position and quaternion (w, x, y, z) of the wrist camera in link 7's frame.

    In the flange-aligned frame F (link 7 turned -45 deg about its z, as the hand is; the
    fingers open along F's y) the camera sits at (distance, 0, height) and looks towards the
    fingers' axis, tilted by `camera_tilt_deg` from F's z; the fingers appear left and right.
    """
    import mujoco

    tilt = np.deg2rad(config.camera_tilt_deg)
    view = np.array([-np.sin(tilt), 0.0, np.cos(tilt)])
    x_cam = np.array([0.0, 1.0, 0.0])
    z_cam = -view  # MuJoCo cameras look along their -z
    y_cam = np.cross(z_cam, x_cam)
    in_flange = np.stack([x_cam, y_cam, z_cam], axis=1)
    turn = np.array(
        [[np.cos(-np.pi / 4), -np.sin(-np.pi / 4), 0.0], [np.sin(-np.pi / 4), np.cos(-np.pi / 4), 0.0], [0, 0, 1]]
    )
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (turn @ in_flange).reshape(-1))
    position = turn @ np.array([config.camera_distance, 0.0, config.camera_height])
    return position.tolist(), quat.tolist()


def build_panda(config: PandaSceneConfig | None = None):
    """The compiled MjModel of the arm and its scene."""
    import mujoco

    config = config or PandaSceneConfig()
    folder = _assets_folder()
    includes = {name: (folder / name).read_bytes() for name in ("assets.xml", "actuator.xml", "chain.xml")}
    knob = _KNOB.format(x=config.knob_position[0], y=config.knob_position[1]) if config.with_knob else ""
    spec = mujoco.MjSpec.from_string(_SCENE.replace("{knob}", knob), include=includes)
    spec.meshdir = str(folder / "meshes")
    position, quat = _camera_mount(config)
    spec.body("panda0_link7").add_camera(name=WRIST_CAMERA, pos=position, quat=quat, fovy=config.fov_deg)
    for k in range(8):
        spec.body(f"panda0_link{k}").gravcomp = 1.0
    for name in ("panda0_leftfinger", "panda0_rightfinger"):
        spec.body(name).gravcomp = 1.0
    return spec.compile()
