"""A real Franka (Panda or FR3) through franky (`pip install franky-control`), and a camera through OpenCV.

Only importable where franky is installed: `FrankyRobot` imports it when it is
made and says how to install it otherwise. Each set-point becomes an
asynchronous franky `JointMotion`, which replaces the one in progress, so
franky's own jerk-limited generator (Ruckig) smooths between the 100 Hz
set-points; lmls's safety filter has already bounded every one of them.
"""

from __future__ import annotations

import numpy as np

from lmls.arm.protocol import RobotError

__all__ = ["FRANKA_JOINT_LOWER", "FRANKA_JOINT_UPPER", "FrankyRobot", "OpenCVCamera"]

FRANKA_JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
FRANKA_JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
"""The Panda's joint limits, radians (Franka's datasheet)."""


def _import_franky():
    try:
        import franky
    except ImportError:
        raise RobotError(
            "--robot franka needs franky, a maintained Python client of libfranka: "
            "`pip install franky-control` (on the robot's real-time PC, matching your libfranka version)"
        ) from None
    return franky


class FrankyRobot:
    """A Franka arm and gripper at `host` (the FCI address), driven by joint set-points."""

    def __init__(self, host: str, dynamics_factor: float = 0.1, grasp_force: float = 20.0) -> None:
        franky = _import_franky()
        self._franky = franky
        try:
            self._robot = franky.Robot(host)
            self._robot.recover_from_errors()
            self._robot.relative_dynamics_factor = dynamics_factor
            self._gripper = franky.Gripper(host)
        except Exception as err:  # franky raises its own exception types
            raise RobotError(f"cannot connect to the Franka at {host} ({err}); is FCI enabled in Desk?") from None
        self._grasp_force = grasp_force
        self.joint_lower = FRANKA_JOINT_LOWER.copy()
        self.joint_upper = FRANKA_JOINT_UPPER.copy()

    def joint_positions(self) -> np.ndarray:
        return np.asarray(self._robot.current_joint_state.position, dtype=np.float64)

    def flange_pose(self) -> np.ndarray:
        pose = self._robot.current_cartesian_state.pose.end_effector_pose
        return np.asarray(pose.matrix, dtype=np.float64)

    def send_joint_setpoint(self, joints: np.ndarray) -> None:
        self._robot.move(self._franky.JointMotion([float(q) for q in joints]), asynchronous=True)

    def set_gripper(self, close: bool) -> None:
        if close:
            self._gripper.grasp_async(0.0, 0.05, self._grasp_force, epsilon_outer=1.0)
        else:
            self._gripper.open_async(0.05)

    def stop(self) -> None:
        self._robot.move(self._franky.JointStopMotion(), asynchronous=False)


class OpenCVCamera:
    """A camera OpenCV can open (a device index such as "0", or a stream URL), frames as RGB."""

    def __init__(self, source: str, image_size: int) -> None:
        import cv2

        self._cv2 = cv2
        self._capture = cv2.VideoCapture(int(source) if source.isdigit() else source)
        if not self._capture.isOpened():
            raise RobotError(f"OpenCV cannot open camera {source!r}; check the device index or URL")
        self.image_size = image_size

    def read(self) -> np.ndarray:
        ok, frame = self._capture.read()
        if not ok:
            raise RobotError("the camera returned no frame")
        height, width = frame.shape[:2]
        side = min(height, width)
        top, left = (height - side) // 2, (width - side) // 2
        square = frame[top : top + side, left : left + side]
        resized = self._cv2.resize(square, (self.image_size, self.image_size), interpolation=self._cv2.INTER_AREA)
        return self._cv2.cvtColor(resized, self._cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        self._capture.release()
