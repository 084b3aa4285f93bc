"""`knob`: turn a knob to a goal angle with the simulated Franka Panda's wrist rotation.

The paper's knob task needs rotation actions (the 12-d `matrix` encoding):
the hand comes down over the knob with its fingers either side of the fin,
closes, turns the wrist about the vertical until the knob reaches the goal
angle, opens and lifts. Meta-World's Sawyer cannot rotate its hand, so this task
runs on the Panda of `lmls.robot` (mink IK, position actuators, a wrist camera).

It answers the same interface as the Meta-World tasks (`SimTask`), so `lmls
collect --task knob`, `lmls train --encoding matrix` and `lmls eval --task knob`
work unchanged. One step is one control step (5 Hz): the action is
[dx, dy, dz, grip, dyaw] with 1 = 2 cm and 1 = 10 degrees (camera
yaw about the world vertical), clipped to [-1, 1], and grip > 0 closes. Each
step drives the flange there by IK through the safety filter and 20 set-points.
A start (seed) draws the knob's angle in [-30, 30] deg, the goal turn in
[40, 90] deg counter-clockwise, and the hand's start offset. Success: the knob
within 8 deg of the goal angle, released, and the hand back above 12 cm (the goal
image's view).
"""

from __future__ import annotations

import numpy as np

from lmls import geometry
from lmls.arm.kinematics import ArmKinematics
from lmls.arm.motion import plan_step, setpoints
from lmls.arm.panda_scene import ARM_JOINTS, FLANGE_SITE, HOME_JOINTS, PandaSceneConfig
from lmls.arm.protocol import UnreachablePoseError
from lmls.arm.safety import SafetyFilter, SafetyLimits
from lmls.envs.expert_run import run_expert
from lmls.envs.sim_camera import SimCameraConfig
from lmls.errors import ConfigError

__all__ = ["GRASP_HEIGHT", "SUCCESS_DEG", "YAW_UNIT_DEG", "KnobExpert", "KnobTask"]

TRANSLATION_UNIT = 0.02
"""Metres of flange translation per action unit."""
YAW_UNIT_DEG = 10.0
"""Degrees of wrist yaw per action unit."""
LIFTED_HEIGHT = 0.12
"""Success also needs the hand back up, above this height (metres), as in the goal image."""
SUCCESS_DEG = 8.0
"""The knob must end within this of the goal angle, degrees."""
GRASP_HEIGHT = 0.095
"""Flange height while turning, metres: the fingertips, 5 cm below it, reach 0.045; the fin spans 0.03-0.09."""
TRAVEL_HEIGHT = 0.16
"""Flange height when moving over the table, metres."""
SETPOINTS_PER_STEP = 20
"""100 Hz set-points per 5 Hz control step."""
SETTLE_SETPOINTS = 20
"""Extra set-point periods after each step for the arm to catch up with its last set-point."""


def _wrap(angle: float) -> float:
    """An angle in radians wrapped to [-pi, pi)."""
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


def _yaw(pose: np.ndarray) -> float:
    """Yaw of a flange pose about the world vertical: the angle of its x axis in the table plane, radians."""
    return float(np.arctan2(pose[1, 0], pose[0, 0]))


class KnobExpert:
    """Scripted: over the knob with the fingers across the fin, down, close, turn, open, lift."""

    def __init__(self) -> None:
        self.turned = False

    def reset(self) -> None:
        self.turned = False

    def action(self, task: KnobTask) -> np.ndarray:
        flange = task.arm.flange_pose()
        position = flange[:3, 3]
        knob_xy = np.asarray(task.arm.config.knob_position)
        fin = task.arm.knob_angle()
        # The fingers close along the flange's y: across the fin (which lies along the knob's x) at yaw = fin.
        align = _wrap(_wrap(fin - _yaw(flange)) * 2) / 2  # the fin is symmetric: the nearer of yaw and yaw + 180
        offset = knob_xy - position[:2]
        remaining = _wrap(task.goal_angle - fin)
        if abs(remaining) < np.deg2rad(2.0) and task.arm.gripper_closed:
            self.turned = True
        action = np.zeros(5)
        if self.turned:  # open, then lift
            action[3] = -1.0
            if not task.arm.gripper_closed:
                action[2] = (TRAVEL_HEIGHT - position[2]) / TRANSLATION_UNIT
            return np.clip(action, -1.0, 1.0)
        over = np.linalg.norm(offset) < 0.004 and abs(align) < np.deg2rad(3.0)
        if not over:  # above the knob, fingers across the fin (rising first if low)
            action[:2] = offset / TRANSLATION_UNIT if position[2] > GRASP_HEIGHT + 0.05 else 0.0
            action[2] = (TRAVEL_HEIGHT - position[2]) / TRANSLATION_UNIT if position[2] < GRASP_HEIGHT + 0.05 else 0.0
            action[4] = np.rad2deg(align) / YAW_UNIT_DEG
            action[3] = -1.0
        elif position[2] > GRASP_HEIGHT + 0.004:  # down to the fin
            action[2] = (GRASP_HEIGHT - position[2]) / TRANSLATION_UNIT
            action[3] = -1.0
        elif not task.arm.gripper_closed:  # close on the fin
            action[3] = 1.0
        else:  # turn the wrist, the knob with it
            action[3] = 1.0
            action[4] = np.rad2deg(remaining) / YAW_UNIT_DEG
        return np.clip(action, -1.0, 1.0)


class KnobTask:
    """The knob task on the simulated Panda, with the interface of `lmls.envs.metaworld_tasks.SimTask`."""

    fps = 5
    """Control steps per second."""

    def __init__(self, name: str, camera: SimCameraConfig | None = None, setpoint_hz: float = 100.0) -> None:
        from lmls.envs.metaworld_tasks import TASKS
        from lmls.envs.sim_arm import SimArm

        self.name = name
        self.spec = TASKS.get(name)
        self.camera = camera or SimCameraConfig()
        stock = SimCameraConfig(image_size=self.camera.image_size, shadows=self.camera.shadows)
        changed = [
            f for f in ("fov", "mount_offset", "tilt", "table_texture") if getattr(self.camera, f) != getattr(stock, f)
        ]
        if changed:
            raise ConfigError(
                f"task {name}: its Panda wrist camera takes only --image-size; {', '.join(changed)} apply to the "
                "Meta-World tasks (set the Panda camera in PandaSceneConfig)"
            )
        self.arm = SimArm(PandaSceneConfig(image_size=self.camera.image_size), setpoint_hz=setpoint_hz)
        self.kinematics = ArmKinematics(self.arm.model, ARM_JOINTS, FLANGE_SITE)
        limits = SafetyLimits(min_height=0.085, max_translation=0.03, max_rotation_deg=15.0, max_joint_velocity=2.0)
        self.safety = SafetyFilter(limits, self.arm.joint_lower, self.arm.joint_upper, log_events=False)
        self.expert = KnobExpert()
        self.experts = [self.expert]
        self.expert_name = "knob"
        self.goal_angle = 0.0
        self._hand_eye = self.arm.hand_eye()

    # --- episodes ----------------------------------------------------------------------------

    def _start(self, seed: int) -> tuple[float, float, np.ndarray]:
        rng = np.random.default_rng([int(seed) % 2**32, 7])
        knob = np.deg2rad(rng.uniform(-30.0, 30.0))
        goal = knob + np.deg2rad(rng.uniform(40.0, 90.0))
        hand = np.r_[rng.uniform(-0.05, 0.05, 2), rng.uniform(-0.02, 0.02)]
        return knob, goal, hand

    def reset(self, seed: int):
        knob, self.goal_angle, hand = self._start(seed)
        self.arm.reset(knob_angle=knob)
        start = geometry.compose(geometry.make_transform(np.eye(3), hand), self.arm.flange_pose())
        try:
            joints = self.kinematics.inverse(start, HOME_JOINTS)
        except UnreachablePoseError:  # an unreachable offset falls back to home
            joints = HOME_JOINTS
        self.arm.reset(joints=joints, knob_angle=knob)
        self.expert.reset()
        self.safety.events.clear()
        return self._observe()

    def select_expert(self, k: int) -> str:
        return self.expert_name

    def expert_action(self) -> np.ndarray:
        return self.expert.action(self)

    @property
    def expert_unit_m(self) -> float:
        """Metres of world-frame flange translation per unit of an expert action's first three entries."""
        return TRANSLATION_UNIT

    def expert_goal(
        self,
        seed: int,
        max_steps: int,
        settle_steps: int = 2,
        noise: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, bool]:
        solved = run_expert(self, seed, max_steps, settle_steps, noise, rng)
        return self.arm.read(), solved

    # --- acting --------------------------------------------------------------------------------

    def step(self, action: np.ndarray, render: bool = True):
        """Applies [dx, dy, dz, grip, dyaw] (TRANSLATION_UNIT metres and YAW_UNIT_DEG degrees, clipped to [-1, 1])."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        flange = self.arm.flange_pose()
        rotation = geometry.from_rotation_vector(np.array([0.0, 0.0, np.deg2rad(action[4] * YAW_UNIT_DEG)]))
        target = geometry.make_transform(
            rotation[:3, :3] @ flange[:3, :3], flange[:3, 3] + action[:3] * TRANSLATION_UNIT
        )
        self.arm.set_gripper(bool(action[3] > 0))
        self._drive_flange(target)
        return self._observe(render)

    def command_for_motion(self, motion_camera: np.ndarray, gripper_close: bool | None) -> np.ndarray:
        """The [dx, dy, dz, grip, dyaw] action nearest to moving the camera by `motion_camera`."""
        flange = self.arm.flange_pose()
        target = geometry.compose(flange, geometry.camera_motion_to_robot_motion(motion_camera, self._hand_eye))
        shift = (target[:3, 3] - flange[:3, 3]) / TRANSLATION_UNIT
        yaw = np.rad2deg(_wrap(_yaw(target) - _yaw(flange))) / YAW_UNIT_DEG
        return np.clip(np.r_[shift, 1.0 if gripper_close else -1.0, yaw], -1.0, 1.0)

    def move_camera(
        self,
        motion_camera: np.ndarray,
        gripper_close: bool | None,
        substeps: int = 5,
        tolerance: float = 0.002,
        render: bool = True,
    ):
        """Drives the wrist camera by `motion_camera` (rotation included) through IK; returns (step, set-points).
        `render=False` leaves the step without an image."""
        flange = self.arm.flange_pose()
        target = geometry.compose(flange, geometry.camera_motion_to_robot_motion(motion_camera, self._hand_eye))
        self.arm.set_gripper(bool(gripper_close))
        sent = self._drive_flange(target)
        return self._observe(render), sent

    def actuate_gripper(self, close: bool, steps: int):
        self.arm.set_gripper(close)
        self.arm.settle(steps * SETPOINTS_PER_STEP)
        return self._observe(), steps

    def _drive_flange(self, target: np.ndarray) -> int:
        """Moves the flange towards `target` within the task's safety limits; returns the set-points sent."""
        start = self.arm.joint_positions()
        step = plan_step(self.safety, self.kinematics, start, self.kinematics.forward(start), target, 1.0 / self.fps)
        if step.joints is None:  # refused or unreachable: hold still this step
            self.arm.settle(SETPOINTS_PER_STEP)
            return SETPOINTS_PER_STEP
        for setpoint in setpoints(start, step.joints, SETPOINTS_PER_STEP):
            self.arm.send_joint_setpoint(setpoint)
        self.arm.settle(SETTLE_SETPOINTS)
        return SETPOINTS_PER_STEP + SETTLE_SETPOINTS

    # --- observation ---------------------------------------------------------------------------

    def state(self) -> np.ndarray:
        """[hand x, y, z, gripper closed, knob angle, goal angle, hand yaw]."""
        flange = self.arm.flange_pose()
        return np.array(
            [*flange[:3, 3], float(self.arm.gripper_closed), self.arm.knob_angle(), self.goal_angle, _yaw(flange)]
        )

    def knob_error_deg(self) -> float:
        """How far the knob is from the goal angle, degrees."""
        return float(np.rad2deg(abs(_wrap(self.arm.knob_angle() - self.goal_angle))))

    def success(self) -> bool:
        lifted = self.arm.flange_pose()[2, 3] > LIFTED_HEIGHT
        return bool(self.knob_error_deg() < SUCCESS_DEG and not self.arm.gripper_closed and lifted)

    def _observe(self, render: bool = True):
        from lmls.envs.metaworld_tasks import SimStep

        image = self.arm.read() if render else np.zeros((0, 0, 3), np.uint8)
        error = self.knob_error_deg()
        success = self.success()
        info = {"knob_error_deg": error, "success": float(success)}
        return SimStep(image, self.arm.camera_pose(), self.state(), -error, success, info, success)

    def camera_pose(self) -> np.ndarray:
        return self.arm.camera_pose()

    def render(self) -> np.ndarray:
        return self.arm.read()

    def render_displaced(self, offset: np.ndarray) -> np.ndarray:
        return self.arm.read_displaced(offset)

    def close(self) -> None:
        self.arm.close()

    def __enter__(self) -> KnobTask:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
