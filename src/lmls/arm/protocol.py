"""What lmls needs from a robot arm and from a camera, and the errors they raise.

The run loop (`lmls.robot.loop`) only ever talks to these two protocols, so a
simulated arm and a real Franka are interchangeable. Poses are 4x4
`transform_flange_to_base`: the end-effector (flange/TCP) frame in the robot's
base frame, metres.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from lmls.errors import LmlsError

__all__ = ["Camera", "Robot", "RobotError", "SafetyViolation", "UnreachablePoseError"]


class RobotError(LmlsError):
    """A robot or camera cannot do what was asked (not connected, not ready, fault)."""


class UnreachablePoseError(RobotError):
    """Inverse kinematics found no joint configuration for a pose within the joint limits."""


class SafetyViolation(RobotError):
    """A command broke a safety limit and was not sent."""


@runtime_checkable
class Robot(Protocol):
    """An arm commanded by joint position set-points."""

    joint_lower: np.ndarray
    """(n,) lower joint limits, radians."""
    joint_upper: np.ndarray
    """(n,) upper joint limits, radians."""

    def joint_positions(self) -> np.ndarray:
        """(n,) measured joint positions, radians."""

    def flange_pose(self) -> np.ndarray:
        """(4, 4) measured transform_flange_to_base, metres."""

    def send_joint_setpoint(self, joints: np.ndarray) -> None:
        """Commands one (n,) joint position set-point (radians); returns without waiting for the motion."""

    def set_gripper(self, close: bool) -> None:
        """Closes (True) or opens (False) the gripper."""

    def stop(self) -> None:
        """Stops the arm where it is, as fast as it safely can."""


@runtime_checkable
class Camera(Protocol):
    """The wrist camera."""

    def read(self) -> np.ndarray:
        """The latest (H, W, 3) uint8 RGB frame."""
