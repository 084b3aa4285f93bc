"""The simulated Franka Panda: a `Robot` and its wrist `Camera` in MuJoCo.

Set-points drive the Panda's position actuators; each one advances the physics
by one set-point period (10 ms at 100 Hz), so a run loop that streams set-points
in real time runs the simulation in real time. A lock makes the camera safe to
read from the control thread while the set-point thread steps the physics.
"""

from __future__ import annotations

import os
import threading

import numpy as np

from lmls import geometry
from lmls.arm.panda_scene import (
    ARM_JOINTS,
    FINGER_ACTUATORS,
    FINGER_CLOSED,
    FINGER_OPEN,
    FLANGE_SITE,
    HOME_JOINTS,
    KNOB_JOINT,
    WRIST_CAMERA,
    PandaSceneConfig,
    build_panda,
)
from lmls.envs.sim_camera import make_renderer, render_displaced

__all__ = ["SimArm"]


class SimArm:
    """A Panda on a table with a knob, rendered from its wrist camera."""

    thread_bound = True
    """Its camera renders with an OpenGL context of the thread that made it, so it is read in that thread."""

    def __init__(self, config: PandaSceneConfig | None = None, setpoint_hz: float = 100.0) -> None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        import mujoco

        self._mujoco = mujoco
        self.config = config or PandaSceneConfig()
        self.model = build_panda(self.config)
        self.data = mujoco.MjData(self.model)
        model = self.model
        joint_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in ARM_JOINTS]
        self._qpos = np.array([model.jnt_qposadr[j] for j in joint_ids])
        self._qvel = np.array([model.jnt_dofadr[j] for j in joint_ids])
        self.joint_lower = model.jnt_range[joint_ids, 0].copy()
        self.joint_upper = model.jnt_range[joint_ids, 1].copy()
        actuator = mujoco.mjtObj.mjOBJ_ACTUATOR
        self._arm_ctrl = np.array([mujoco.mj_name2id(model, actuator, j.removeprefix("robot:")) for j in ARM_JOINTS])
        self._finger_ctrl = np.array([mujoco.mj_name2id(model, actuator, a) for a in FINGER_ACTUATORS])
        self._camera = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, WRIST_CAMERA)
        self._knob = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, KNOB_JOINT)
        self.substeps = max(1, round(1.0 / (setpoint_hz * model.opt.timestep)))
        """Physics steps per set-point."""
        self._lock = threading.Lock()
        self._renderer = make_renderer(model, self.config.image_size, self.config.image_size)
        self.gripper_closed = False
        self.reset()

    # --- scene ---------------------------------------------------------------------------

    def reset(self, joints: np.ndarray | None = None, knob_angle: float = 0.0) -> None:
        """The arm at `joints` (default: home, above the knob), the gripper open, the knob at `knob_angle` rad."""
        mujoco = self._mujoco
        with self._lock:
            mujoco.mj_resetData(self.model, self.data)
            q = HOME_JOINTS if joints is None else np.asarray(joints, dtype=np.float64)
            self.data.qpos[self._qpos] = q
            self.data.ctrl[self._arm_ctrl] = q
            self.data.ctrl[self._finger_ctrl] = FINGER_OPEN
            for finger in ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2"):
                self.data.joint(finger).qpos = FINGER_OPEN
            if self._knob >= 0:
                self.data.qpos[self.model.jnt_qposadr[self._knob]] = knob_angle
            mujoco.mj_forward(self.model, self.data)
        self.gripper_closed = False

    def knob_angle(self) -> float:
        """The knob's angle, radians (0 if the scene has no knob)."""
        if self._knob < 0:
            return 0.0
        return float(self.data.qpos[self.model.jnt_qposadr[self._knob]])

    def camera_pose(self) -> np.ndarray:
        """(4, 4) world pose of the wrist camera, OpenCV convention."""
        data = self.data
        pose_gl = geometry.make_transform(data.cam_xmat[self._camera].reshape(3, 3), data.cam_xpos[self._camera])
        return geometry.opengl_to_opencv_camera(pose_gl)

    def hand_eye(self) -> np.ndarray:
        """The true hand-eye transform T_cr (flange frame -> camera frame) of the simulated mount."""
        return geometry.relative_transform(self.camera_pose(), self.flange_pose())

    # --- Robot ---------------------------------------------------------------------------

    def joint_positions(self) -> np.ndarray:
        return self.data.qpos[self._qpos].copy()

    def joint_velocities(self) -> np.ndarray:
        return self.data.qvel[self._qvel].copy()

    def flange_pose(self) -> np.ndarray:
        site = self.data.site(FLANGE_SITE)
        return geometry.make_transform(site.xmat.reshape(3, 3).copy(), site.xpos.copy())

    def send_joint_setpoint(self, joints: np.ndarray) -> None:
        with self._lock:
            self.data.ctrl[self._arm_ctrl] = joints
            for _ in range(self.substeps):
                self._mujoco.mj_step(self.model, self.data)

    def settle(self, setpoints: int) -> None:
        """Advances the physics by `setpoints` periods, the targets held."""
        for _ in range(setpoints):
            self.send_joint_setpoint(self.data.ctrl[self._arm_ctrl].copy())

    def set_gripper(self, close: bool) -> None:
        with self._lock:
            self.data.ctrl[self._finger_ctrl] = FINGER_CLOSED if close else FINGER_OPEN
        self.gripper_closed = bool(close)

    def stop(self) -> None:
        with self._lock:
            self.data.ctrl[self._arm_ctrl] = self.data.qpos[self._qpos]

    # --- Camera --------------------------------------------------------------------------

    def read(self) -> np.ndarray:
        with self._lock:
            self._renderer.update_scene(self.data, camera=self._camera)
            return self._renderer.render().copy()

    def read_displaced(self, offset: np.ndarray) -> np.ndarray:
        """The wrist camera's image from its pose moved by `offset` ((4, 4), camera frame), the scene unchanged."""
        with self._lock:
            return render_displaced(self._renderer, self.data, self._camera, offset)

    def close(self) -> None:
        self._renderer.close()
