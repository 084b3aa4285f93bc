"""One commanded motion, from a flange target to joint set-points within the safety limits.

Shared by `lmls run`'s loop and the simulated knob task, so both go through the
same path: the pose filter, inverse kinematics from the starting joints, the
joint-step filter, and set-points linearly interpolated over the step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lmls.arm.kinematics import ArmKinematics
from lmls.arm.protocol import UnreachablePoseError
from lmls.arm.safety import SafetyFilter

__all__ = ["JointStep", "plan_step", "setpoints"]


@dataclass
class JointStep:
    """The joint target of one step (None: nothing to send, the arm holds) and why."""

    joints: np.ndarray | None
    """(n,) joint target within the limits, or None."""
    pose: np.ndarray | None
    """The flange target after the pose filter (None: refused)."""
    clamped: bool
    """The pose filter changed or refused the target."""
    unreachable: str | None = None
    """IK's message when no joint configuration reaches the pose."""


def plan_step(
    safety: SafetyFilter,
    kinematics: ArmKinematics,
    start: np.ndarray,
    current: np.ndarray,
    target: np.ndarray,
    duration: float,
) -> JointStep:
    """The joints moving the flange from `current` (the pose at joints `start`) towards `target` in `duration` s."""
    verdict = safety.filter_pose(current, target)
    if verdict.pose is None:
        return JointStep(None, None, True)
    try:
        joints = kinematics.inverse(verdict.pose, start)
    except UnreachablePoseError as err:
        return JointStep(None, verdict.pose, bool(verdict.events), str(err))
    return JointStep(safety.filter_joints(start, joints, duration).joints, verdict.pose, bool(verdict.events))


def setpoints(start: np.ndarray, joints: np.ndarray, count: int, hold: int = 0) -> np.ndarray:
    """(count + hold, n) set-points: `count` evenly spaced from `start` to `joints`, then `joints` `hold` times."""
    fractions = np.arange(1, count + 1)[:, None] / count
    return np.concatenate([start + (joints - start) * fractions, np.repeat(joints[None], hold, axis=0)])
