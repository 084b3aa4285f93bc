"""Forward and inverse kinematics of an arm from its MuJoCo model, with mink.

`ArmKinematics.inverse` solves differential IK (mink's QP, joint limits as
constraints, a light posture task towards the start configuration to keep the
solution near it) until the flange is within tolerance of the target, and
raises `UnreachablePoseError` when it is not.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lmls import geometry
from lmls.arm.protocol import UnreachablePoseError

__all__ = ["ArmKinematics"]


class ArmKinematics:
    """FK/IK of the joints `joints` of `model` for the flange site `site`."""

    def __init__(
        self,
        model,
        joints: Sequence[str],
        site: str,
        position_tolerance: float = 1e-3,
        rotation_tolerance: float = 1e-2,
        max_iterations: int = 200,
    ) -> None:
        import mink
        import mujoco

        self._mink = mink
        self.model = model
        self.site = site
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joints]
        self.qpos_index = np.array([model.jnt_qposadr[j] for j in ids])
        ranges = np.array([model.jnt_range[j] for j in ids])
        self.joint_lower, self.joint_upper = ranges[:, 0].copy(), ranges[:, 1].copy()
        self.position_tolerance = position_tolerance
        self.rotation_tolerance = rotation_tolerance
        self.max_iterations = max_iterations
        self._configuration = mink.Configuration(model)
        self._task = mink.FrameTask(site, "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1e-3)
        self._posture = mink.PostureTask(model, cost=1e-3)
        self._limits = [mink.ConfigurationLimit(model, min_distance_from_limits=1e-3)]

    def _set(self, joints: np.ndarray) -> None:
        q = self._configuration.q.copy()
        q[self.qpos_index] = joints
        self._configuration.update(q)

    def forward(self, joints: np.ndarray) -> np.ndarray:
        """(4, 4) transform_flange_to_base at joint positions `joints`."""
        self._set(np.asarray(joints, dtype=np.float64))
        return self._configuration.get_transform_frame_to_world(self.site, "site").as_matrix()

    def inverse(self, target: np.ndarray, start: np.ndarray) -> np.ndarray:
        """Joint positions putting the flange at `target` (4, 4), starting the search from `start`."""
        mink = self._mink
        target = geometry.check_se3(target, "IK target", atol=1e-4)
        self._set(np.asarray(start, dtype=np.float64))
        self._posture.set_target(self._configuration.q.copy())
        self._task.set_target(mink.SE3.from_matrix(target))
        dt = 0.05
        for _ in range(self.max_iterations):
            error = self._task.compute_error(self._configuration)
            close = np.linalg.norm(error[:3]) < self.position_tolerance
            if close and np.linalg.norm(error[3:]) < self.rotation_tolerance:
                return self._configuration.q[self.qpos_index].copy()
            velocity = mink.solve_ik(
                self._configuration, [self._task, self._posture], dt, "daqp", damping=1e-3, limits=self._limits
            )
            self._configuration.integrate_inplace(velocity, dt)
        reached = self._configuration.get_transform_frame_to_world(self.site, "site").as_matrix()
        raise UnreachablePoseError(
            f"no joint configuration within the limits puts the flange at {np.round(target[:3, 3], 3).tolist()} m: "
            f"the closest found is {geometry.translation_distance(reached, target) * 100:.1f} cm and "
            f"{np.rad2deg(geometry.rotation_distance(reached, target)):.1f} deg away after {self.max_iterations} "
            "iterations; the arm was not moved"
        )
