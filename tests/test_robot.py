"""The robot path: safety limits (fuzzed), kinematics, the simulated Panda, the run loop, hand-eye calibration."""

from __future__ import annotations

import json
import sys
import time
import types
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lmls import geometry
from lmls.arm.kinematics import ArmKinematics
from lmls.arm.panda_scene import ARM_JOINTS, FLANGE_SITE, HOME_JOINTS, build_panda
from lmls.arm.protocol import Robot, RobotError, SafetyViolation, UnreachablePoseError
from lmls.arm.safety import OnViolation, SafetyFilter, SafetyLimits
from lmls.config_io import flat_config
from lmls.control.controller import Action
from lmls.errors import ConfigError, SourceError
from lmls.robot.calibration import CalibrateConfig, calibrate, detect_board, solve_hand_eye
from lmls.robot.loop import RobotSetup, RunConfig, drive, timing_summary

LIMITS = SafetyLimits()
JOINT_LOWER = -np.ones(7) * 2.5
JOINT_UPPER = np.ones(7) * 2.5


def _inside(pose: np.ndarray, limits: SafetyLimits) -> bool:
    p = pose[:3, 3]
    return bool(np.all(p >= limits.box_min - 1e-9) and np.all(p <= limits.box_max + 1e-9))


finite = st.floats(-1e3, 1e3, allow_nan=False)
adversarial = st.one_of(finite, st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0]))


@st.composite
def current_poses(draw: st.DrawFn) -> np.ndarray:
    low, high = LIMITS.box_min, LIMITS.box_max
    position = [draw(st.floats(float(a), float(b))) for a, b in zip(low, high, strict=True)]
    rotvec = [draw(st.floats(-3.0, 3.0)) for _ in range(3)]
    return geometry.from_rotation_vector(np.array(rotvec), np.array(position))


@st.composite
def targets(draw: st.DrawFn, current: np.ndarray) -> np.ndarray:
    kind = draw(st.sampled_from(["small", "large", "garbage", "non_rigid"]))
    if kind == "garbage":
        return np.array([[draw(adversarial) for _ in range(4)] for _ in range(4)])
    scale = 0.02 if kind == "small" else 2.0
    rotvec = np.array([draw(st.floats(-scale * 3, scale * 3)) for _ in range(3)])
    shift = np.array([draw(st.floats(-scale, scale)) for _ in range(3)])
    target = geometry.compose(current, geometry.from_rotation_vector(rotvec, shift))
    if kind == "non_rigid":
        target[:3, :3] *= draw(st.floats(0.5, 2.0).filter(lambda s: abs(s - 1) > 0.01))
    return target


@settings(max_examples=300, deadline=None)
@given(data=st.data(), refuse=st.booleans())
def test_fuzzed_pose_targets_never_leave_the_limits(data: st.DataObject, refuse: bool) -> None:
    limits = SafetyLimits(on_violation=OnViolation.REFUSE if refuse else OnViolation.CLAMP)
    current = data.draw(current_poses())
    target = data.draw(targets(current))
    verdict = SafetyFilter(limits, JOINT_LOWER, JOINT_UPPER).filter_pose(current, target)
    if verdict.pose is None:
        assert verdict.events, "a refusal is always logged"
        return
    pose = verdict.pose
    assert np.all(np.isfinite(pose)) and geometry.is_se3(pose, atol=1e-6)
    assert _inside(pose, limits)
    assert geometry.translation_distance(current, pose) <= limits.max_translation + 1e-9
    assert geometry.rotation_distance(current, pose) <= limits.max_rotation + 1e-6
    if refuse:
        np.testing.assert_allclose(pose, target)  # refuse mode never alters a command, it only drops it
        assert not verdict.events
    elif not verdict.events:
        np.testing.assert_allclose(pose, target)


@settings(max_examples=300, deadline=None)
@given(
    start=st.lists(st.floats(-2.4, 2.4), min_size=7, max_size=7),
    target=st.lists(adversarial, min_size=7, max_size=7),
    refuse=st.booleans(),
)
def test_fuzzed_joint_targets_respect_limits_and_speed(start: list[float], target: list[float], refuse: bool) -> None:
    limits = SafetyLimits(on_violation=OnViolation.REFUSE if refuse else OnViolation.CLAMP)
    safety = SafetyFilter(limits, JOINT_LOWER, JOINT_UPPER)
    verdict = safety.filter_joints(np.array(start), np.array(target), duration=0.2)
    if verdict.joints is None:
        assert verdict.events
        return
    joints = verdict.joints
    assert np.all(np.isfinite(joints)) and np.all(joints >= JOINT_LOWER) and np.all(joints <= JOINT_UPPER)
    assert np.max(np.abs(joints - np.array(start))) / 0.2 <= limits.max_joint_velocity + 1e-9
    safety.check_setpoint(np.array(start), np.array(start) + (joints - np.array(start)) / 20, 0.01)  # never raises


def test_safety_clamps_known_cases_and_the_last_check_refuses() -> None:
    safety = SafetyFilter(SafetyLimits(), JOINT_LOWER, JOINT_UPPER)
    current = geometry.make_transform(np.diag([1.0, -1, -1]), np.array([0.5, 0.0, 0.05]))
    down = geometry.compose(current, geometry.make_transform(np.eye(3), np.array([0.0, 0.0, 0.04])))  # camera z: down
    verdict = safety.filter_pose(current, down)
    assert verdict.pose[2, 3] == pytest.approx(LIMITS.min_height) and verdict.events[0].limit == "workspace"
    far = geometry.with_translation(current, np.array([0.5, 0.3, 0.05]))
    clamped = safety.filter_pose(current, far).pose
    assert geometry.translation_distance(current, clamped) == pytest.approx(LIMITS.max_translation)
    with pytest.raises(SafetyViolation, match="rad/s"):
        safety.check_setpoint(np.zeros(7), np.full(7, 0.5), 0.01)
    with pytest.raises(SafetyViolation, match="joint limits"):
        safety.check_setpoint(np.zeros(7), np.full(7, 3.0), 10.0)
    with pytest.raises(SafetyViolation, match="outside the workspace"):
        safety.check_start(geometry.with_translation(current, np.array([1.5, 0.0, 0.3])))
    with pytest.raises(Exception, match="min_height"):
        SafetyLimits(min_height=-1.0)


@pytest.fixture(scope="module")
def panda():
    return build_panda()


def test_kinematics_round_trip_and_unreachable(panda) -> None:
    kinematics = ArmKinematics(panda, ARM_JOINTS, FLANGE_SITE)
    home = kinematics.forward(HOME_JOINTS)
    np.testing.assert_allclose(home[:3, 3], [0.55, 0.0, 0.20], atol=2e-3)
    assert geometry.rotation_distance(home, geometry.make_transform(np.diag([1.0, -1, -1]), home[:3, 3])) < 0.01
    rng = np.random.default_rng(0)
    for _ in range(5):
        goal = kinematics.forward(HOME_JOINTS + rng.uniform(-0.2, 0.2, 7))
        solution = kinematics.inverse(goal, HOME_JOINTS)
        reached = kinematics.forward(solution)
        assert geometry.translation_distance(reached, goal) < 1e-3
        assert geometry.rotation_distance(reached, goal) < 1e-2
        assert np.all(solution >= kinematics.joint_lower) and np.all(solution <= kinematics.joint_upper)
    with pytest.raises(UnreachablePoseError, match="the arm was not moved"):
        kinematics.inverse(geometry.with_translation(home, np.array([2.0, 0.0, 0.2])), HOME_JOINTS)


class Scripted:
    """A controller that asks for the same camera motion every step, optionally tripping something at step k."""

    def __init__(self, motion: np.ndarray, done_at: int | None = None, hook=None) -> None:
        self.motion, self.done_at, self.hook, self.steps = motion, done_at, hook, 0

    def reset(self, seed: int | None = None) -> None:
        self.steps = 0

    def act(self, image: np.ndarray, goal: np.ndarray) -> Action:
        assert image.shape == (48, 48, 3) and image.dtype == np.uint8
        self.steps += 1
        if self.hook is not None:
            self.hook(self.steps)
        return Action(self.motion, gripper_close=self.steps > 2, done=self.steps == self.done_at)


@pytest.fixture
def arm():
    from lmls.arm.panda_scene import PandaSceneConfig
    from lmls.envs.sim_arm import SimArm

    arm = SimArm(PandaSceneConfig(image_size=48))
    yield arm
    arm.close()


def _config(tmp_path: Path, **kwargs: object) -> RunConfig:
    return RunConfig(checkpoint=tmp_path / "unused", goal=tmp_path / "unused.png", keys=False, **kwargs)


def test_drive_moves_the_camera_by_the_commanded_camera_motion(arm, tmp_path: Path) -> None:
    assert isinstance(arm, Robot)
    camera_before = arm.camera_pose()
    step = geometry.make_transform(np.eye(3), np.array([0.01, -0.005, 0.0]))  # camera frame: right and up
    setup = RobotSetup(arm, arm, arm.model, arm.hand_eye())
    result = drive(
        _config(tmp_path, max_steps=6, realtime=False),
        Scripted(step),
        setup,
        np.zeros((48, 48, 3), np.uint8),
        tmp_path / "out",
    )
    arm.settle(50)
    moved = geometry.relative_transform(camera_before, arm.camera_pose())
    np.testing.assert_allclose(moved[:3, 3], [0.06, -0.03, 0.0], atol=4e-3)  # 6 steps, in the camera's own frame
    assert geometry.rotation_angle(moved) < np.deg2rad(1.0)
    assert arm.gripper_closed and result.stopped_by == "max_steps" and result.safety_events == 0
    info = json.loads((tmp_path / "out" / "run_info.json").read_text())
    assert info["steps"] == 6 and all(s["sent"] for s in info["steps_detail"])


def test_realtime_drive_reports_timing_and_stops_when_done(arm, tmp_path: Path) -> None:
    step = geometry.make_transform(np.eye(3), np.array([0.005, 0.0, 0.0]))
    setup = RobotSetup(arm, arm, arm.model, arm.hand_eye())
    result = drive(
        _config(tmp_path, max_steps=20),
        Scripted(step, done_at=4),
        setup,
        np.zeros((48, 48, 3), np.uint8),
        tmp_path / "rt",
    )
    assert result.stopped_by == "done" and result.steps == 4
    timing = result.timing
    # about 20 set-points a control period over 3 periods; after an overrun (a busy host) the stream skips ahead
    # to the present instead of sending the set-points it missed, so a few may be missing
    assert timing["setpoints"] >= 0.8 * 3 * 20 and 0 <= timing["setpoint_missed"] <= timing["setpoints"]
    assert timing["setpoint_lateness_p99_ms"] >= timing["setpoint_lateness_p50_ms"] >= 0
    assert timing["control_compute_mean_ms"] > 0


def test_estop_and_limits_stop_the_arm(arm, tmp_path: Path) -> None:
    import os
    import signal

    from lmls.robot import loop

    def ctrl_c(step: int) -> None:
        if step == 3:
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C: the e-stop's handler trips it

    step = geometry.make_transform(np.eye(3), np.array([0.0, 0.0, 0.2]))  # 20 cm towards the table per step
    setup = RobotSetup(arm, arm, arm.model, arm.hand_eye())
    goal = np.zeros((48, 48, 3), np.uint8)
    previous = signal.getsignal(signal.SIGINT)
    result = drive(
        _config(tmp_path, max_steps=10, realtime=False), Scripted(step, hook=ctrl_c), setup, goal, tmp_path / "e"
    )
    assert signal.getsignal(signal.SIGINT) is previous  # the e-stop's handler is removed afterwards
    assert result.stopped_by == "e-stop" and result.steps == 3
    info = json.loads((tmp_path / "e" / "run_info.json").read_text())
    assert info["estop_reason"] == "Ctrl-C" and not info["steps_detail"][-1]["done"]
    np.testing.assert_allclose(arm.data.ctrl[:7], arm.joint_positions())  # stopped where it was
    # Clamping: every step shortened to max_translation, and the flange never below the keep-out height.
    arm.reset()
    kinematics = ArmKinematics(arm.model, ARM_JOINTS, FLANGE_SITE)
    limits = SafetyLimits(max_translation=0.03, min_height=0.12)
    result = drive(
        _config(tmp_path, max_steps=6, realtime=False, limits=limits), Scripted(step), setup, goal, tmp_path / "c"
    )
    arm.settle(50)
    assert result.safety_events >= 6
    assert kinematics.forward(arm.joint_positions())[2, 3] > 0.12 - 5e-3
    # A start outside the workspace: refused before anything is sent.
    arm.reset()
    before = arm.joint_positions()
    with pytest.raises(SafetyViolation, match="outside the workspace"):
        drive(
            _config(tmp_path, limits=SafetyLimits(min_height=0.3)),
            Scripted(step),
            setup,
            np.zeros((48, 48, 3), np.uint8),
            tmp_path / "s",
        )
    np.testing.assert_array_equal(arm.joint_positions(), before)
    assert loop.ROBOTS.names() == ["sim-panda", "franka"]


class FaultyCamera:
    """A USB-like camera (read from any thread) showing the arm's view, which from its `fail_at`-th read on stalls
    (`mode` "stall") or raises ("raise")."""

    def __init__(self, arm, fail_at: int, mode: str) -> None:
        self.frame, self.fail_at, self.mode, self.reads = arm.read(), fail_at, mode, 0

    def read(self) -> np.ndarray:
        self.reads += 1
        if self.reads >= self.fail_at:
            if self.mode == "raise":
                raise RuntimeError("USB disconnected")
            time.sleep(5.0)
        return self.frame.copy()


def _stopped_here(arm) -> None:
    """The arm was stopped where it is: its commanded joints are its measured ones."""
    np.testing.assert_allclose(arm.data.ctrl[:7], arm.joint_positions())


@pytest.mark.parametrize("mode", ["stall", "raise"])
def test_a_camera_that_stops_delivering_frames_stops_the_arm(arm, tmp_path: Path, mode: str) -> None:
    step = geometry.make_transform(np.eye(3), np.array([0.005, 0.0, 0.0]))
    setup = RobotSetup(arm, FaultyCamera(arm, 4, mode), arm.model, arm.hand_eye())
    config = _config(tmp_path, max_steps=20, camera_timeout_s=0.3)
    started = time.perf_counter()
    with pytest.raises(RobotError, match=r"the arm was stopped: camera: .*see .*run_info\.json"):
        drive(config, Scripted(step), setup, np.zeros((48, 48, 3), np.uint8), tmp_path / "c")
    if mode == "stall":
        assert time.perf_counter() - started < 3 * 0.2 + 0.3 + 1.0  # three steps, then the timeout, not the stall
    info = json.loads((tmp_path / "c" / "run_info.json").read_text())
    assert info["stopped_by"] == "camera" and info["steps"] == 3
    assert ("camera_timeout_s" in info["fault"]) == (mode == "stall") and info["setpoints_after_estop"] == 0
    _stopped_here(arm)


def test_a_controller_that_raises_stops_the_arm_and_says_so(arm, tmp_path: Path) -> None:
    def boom(step: int) -> None:
        if step == 3:
            raise ValueError("planner state lost")

    step = geometry.make_transform(np.eye(3), np.array([0.005, 0.0, 0.0]))
    setup = RobotSetup(arm, arm, arm.model, arm.hand_eye())
    with pytest.raises(RobotError, match="controller: ValueError: planner state lost"):
        drive(_config(tmp_path, max_steps=10), Scripted(step, hook=boom), setup, np.zeros((48, 48, 3), np.uint8),
              tmp_path / "x")  # fmt: skip
    info = json.loads((tmp_path / "x" / "run_info.json").read_text())
    assert info["stopped_by"] == "controller" and info["steps"] == 2 and info["setpoints_after_estop"] == 0
    _stopped_here(arm)


def test_a_stalled_controller_s_action_is_dropped_and_the_arm_holds(arm, tmp_path: Path) -> None:
    def stall(step: int) -> None:
        if step == 3:
            time.sleep(0.8)

    step = geometry.make_transform(np.eye(3), np.array([0.004, 0.0, 0.0]))
    setup = RobotSetup(arm, arm, arm.model, arm.hand_eye())
    result = drive(_config(tmp_path, max_steps=5, stale_s=0.4), Scripted(step, hook=stall), setup,
                   np.zeros((48, 48, 3), np.uint8), tmp_path / "s")  # fmt: skip
    info = json.loads((tmp_path / "s" / "run_info.json").read_text())
    sent = [d["sent"] for d in info["steps_detail"]]
    assert result.stopped_by == "max_steps" and sent == [True, True, False, True, True]
    assert info["steps_detail"][2]["stale"] and info["steps_detail"][2]["action_latency_s"] >= 0.8
    assert result.timing["holds"] > 0.4 * 100 * 0.5  # the arm held its last target through the stall


def test_ik_that_fails_step_after_step_stops_the_run_with_the_arm_held(arm, tmp_path: Path) -> None:
    far = geometry.make_transform(np.eye(3), np.array([0.0, 0.0, 3.0]))  # 3 m: no joint angles reach it
    setup = RobotSetup(arm, arm, arm.model, arm.hand_eye())
    before = arm.joint_positions()
    result = drive(_config(tmp_path, max_steps=20, realtime=False, max_unreachable=4,
                           limits=SafetyLimits(max_translation=5.0, min_height=-1.0, workspace_min=(-9, -9, -9),
                                               workspace_max=(9, 9, 9))),
                   Scripted(far), setup, np.zeros((48, 48, 3), np.uint8), tmp_path / "u")  # fmt: skip
    info = json.loads((tmp_path / "u" / "run_info.json").read_text())
    assert result.stopped_by == "unreachable" and result.steps == 4 and "4 steps in a row" in info["fault"]
    assert not any(d["sent"] for d in info["steps_detail"])
    np.testing.assert_allclose(arm.joint_positions(), before, atol=1e-3)  # it never moved


def test_an_estop_during_a_setpoint_burst_stops_the_stream_at_once(arm, tmp_path: Path) -> None:
    """The e-stop trips while a step's 20 set-points are streaming; nothing is sent after it (latency: the time
    from the trip to the last set-point sent after it, 0 when none is)."""
    holder: dict = {}

    def trip(step: int) -> None:
        if step == 4:
            time.sleep(0.05)  # inside the previous step's burst of set-points
            holder["estop"].trip("test")

    import lmls.robot.loop as loop

    real = loop.EStop

    class Capturing(real):
        def __enter__(self):
            holder["estop"] = self
            return super().__enter__()

    step = geometry.make_transform(np.eye(3), np.array([0.01, 0.0, 0.0]))
    setup = RobotSetup(arm, arm, arm.model, arm.hand_eye())
    try:
        loop.EStop = Capturing
        result = drive(_config(tmp_path, max_steps=10), Scripted(step, hook=trip), setup,
                       np.zeros((48, 48, 3), np.uint8), tmp_path / "b")  # fmt: skip
    finally:
        loop.EStop = real
    info = json.loads((tmp_path / "b" / "run_info.json").read_text())
    assert result.stopped_by == "e-stop" and info["estop_reason"] == "test"
    assert info["setpoints_after_estop"] == 0 and info["estop_latency_ms"] < 10.0  # at most one already on its way
    assert info["estop_to_stop_ms"] < 100.0  # the loop wakes on the trip rather than at its next 5 Hz tick
    _stopped_here(arm)


def test_blocking_steps_hold_each_target_and_a_solved_task_stops_the_run(arm, tmp_path: Path) -> None:
    sent: list[np.ndarray] = []
    send = arm.send_joint_setpoint
    arm.send_joint_setpoint = lambda joints: (sent.append(joints), send(joints))  # type: ignore[method-assign]
    step = geometry.make_transform(np.eye(3), np.array([0.005, 0.0, 0.0]))
    setup = RobotSetup(arm, arm, arm.model, arm.hand_eye())
    config = _config(tmp_path, max_steps=2, realtime=False, settle_s=0.1)
    drive(config, Scripted(step), setup, np.zeros((48, 48, 3), np.uint8), tmp_path / "b")
    assert len(sent) == 2 * (20 + 10)  # 20 set-points to each target, then 10 holding it (0.1 s at 100 Hz)
    np.testing.assert_array_equal(sent[20], sent[29])
    solved = RobotSetup(arm, arm, arm.model, arm.hand_eye(), solved=lambda: True)
    goal = np.zeros((48, 48, 3), np.uint8)
    result = drive(_config(tmp_path, max_steps=5, realtime=False), Scripted(step), solved, goal, tmp_path / "v")
    assert result.stopped_by == "solved" and result.steps == 1


def test_an_unreachable_target_is_refused_and_the_arm_holds(arm, tmp_path: Path) -> None:
    far = geometry.make_transform(np.eye(3), np.array([2.0, 0.0, 0.0]))  # 2 m to the camera's right
    wide = SafetyLimits(workspace_min=(-5.0, -5.0, 0.0), workspace_max=(5.0, 5.0, 5.0), max_translation=5.0)
    before = arm.joint_positions()
    setup = RobotSetup(arm, arm, arm.model, arm.hand_eye())
    config = _config(tmp_path, max_steps=2, realtime=False, limits=wide)
    result = drive(config, Scripted(far), setup, np.zeros((48, 48, 3), np.uint8), tmp_path / "u")
    info = json.loads((result.out / "run_info.json").read_text())
    assert [s.get("unreachable") for s in info["steps_detail"]] == [True, True]
    assert not any(s["sent"] for s in info["steps_detail"])
    np.testing.assert_allclose(arm.joint_positions(), before, atol=1e-6)


def test_a_late_setpoint_thread_follows_the_path_schedule_instead_of_bursting(monkeypatch: pytest.MonkeyPatch) -> None:
    import time

    from lmls.arm.safety import EStop
    from lmls.robot.loop import SetpointStreamer

    clock = [100.0]
    monkeypatch.setattr(time, "perf_counter", lambda: clock[0])
    safety = SafetyFilter(SafetyLimits(max_joint_velocity=1.0), JOINT_LOWER, JOINT_UPPER)
    streamer = SetpointStreamer(object(), safety, 0.01, EStop(keys=False), np.zeros(7))
    streamer.realtime = True
    streamer.queue(np.linspace(0.001, 0.005, 5)[:, None] * np.ones(7))  # 5 waypoints at 100.01 .. 100.05
    np.testing.assert_allclose(streamer._position(100.005), 0.0005)  # between the start and the first
    np.testing.assert_allclose(streamer._position(100.035), 0.0035)  # a late wake-up: where the path is now
    assert streamer.pending() == 2
    np.testing.assert_allclose(streamer._position(100.2), 0.005)  # the end, once
    streamer.last_sent = np.full(7, 0.005)
    assert streamer._position(100.3) is None  # then a hold
    clock[0] = 101.0
    streamer.queue(np.full((1, 7), 0.006))  # a new path starts from where the last ended, now
    np.testing.assert_allclose(streamer._position(101.005), 0.0055)


def test_timing_summary_counts_missed_deadlines() -> None:
    summary = timing_summary([0.0, 0.001, 0.006, 0.02], 0.01, [0.0], [0.05])
    assert summary["setpoints"] == 4 and summary["setpoint_missed"] == 2
    assert summary["setpoint_lateness_max_ms"] == pytest.approx(20.0)


def test_franky_adapter_maps_calls_and_says_how_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    from lmls.arm.protocol import RobotError
    from lmls.robot.franka import FrankyRobot

    monkeypatch.setitem(sys.modules, "franky", None)
    with pytest.raises(RobotError, match="pip install franky-control"):
        FrankyRobot("172.16.0.2")
    calls: list[tuple] = []

    class FakeRobot:
        relative_dynamics_factor = 1.0

        def __init__(self, host: str) -> None:
            calls.append(("connect", host))
            self.current_joint_state = types.SimpleNamespace(position=list(HOME_JOINTS))
            pose = types.SimpleNamespace(matrix=np.eye(4))
            self.current_cartesian_state = types.SimpleNamespace(pose=types.SimpleNamespace(end_effector_pose=pose))

        def recover_from_errors(self) -> None:
            calls.append(("recover",))

        def move(self, motion, asynchronous: bool = False) -> None:
            calls.append(("move", type(motion).__name__, asynchronous, getattr(motion, "q", None)))

    class FakeGripper:
        def __init__(self, host: str) -> None:
            pass

        def grasp_async(self, width, speed, force, epsilon_outer=0.0) -> None:
            calls.append(("grasp", force))

        def open_async(self, speed) -> None:
            calls.append(("open",))

    fake = types.SimpleNamespace(
        Robot=FakeRobot,
        Gripper=FakeGripper,
        JointMotion=lambda q: types.SimpleNamespace(q=q),
        JointStopMotion=lambda: types.SimpleNamespace(),
    )
    monkeypatch.setitem(sys.modules, "franky", fake)
    robot = FrankyRobot("172.16.0.2", dynamics_factor=0.05)
    assert isinstance(robot, Robot)
    np.testing.assert_allclose(robot.joint_positions(), HOME_JOINTS)
    robot.send_joint_setpoint(HOME_JOINTS)
    robot.set_gripper(True)
    robot.stop()
    assert calls[0] == ("connect", "172.16.0.2") and ("grasp", 20.0) in calls
    assert calls[2][2] is True and calls[2][3] == pytest.approx(list(HOME_JOINTS))


# --- hand-eye calibration ------------------------------------------------------------------


def _synthetic_pairs(rng: np.random.Generator, count: int, noise_mm: float, noise_deg: float):
    camera_to_flange = geometry.from_rotation_vector(np.array([0.1, -0.2, 1.4]), np.array([0.03, 0.08, 0.02]))
    target_in_base = geometry.from_rotation_vector(np.array([3.0, 0.1, 0.0]), np.array([0.6, 0.05, 0.0]))
    flange, target = [], []
    for _ in range(count):
        g = geometry.from_rotation_vector(
            rng.uniform(-0.5, 0.5, 3) + np.array([np.pi, 0, 0]), rng.uniform([0.4, -0.2, 0.3], [0.7, 0.2, 0.5])
        )
        c = geometry.compose(geometry.inverse(camera_to_flange), geometry.inverse(g), target_in_base)
        jitter = geometry.from_rotation_vector(
            rng.normal(scale=np.deg2rad(noise_deg), size=3), rng.normal(scale=noise_mm / 1e3, size=3)
        )
        flange.append(g)
        target.append(geometry.compose(c, jitter))
    return np.array(flange), np.array(target), geometry.inverse(camera_to_flange)


@pytest.mark.parametrize("method", ["tsai", "park", "horaud", "andreff", "daniilidis"])
def test_hand_eye_recovers_the_mount_from_noisy_pairs(method: str) -> None:
    flange, target, truth = _synthetic_pairs(np.random.default_rng(1), 15, noise_mm=0.5, noise_deg=0.1)
    result = solve_hand_eye(flange, target, method)
    error_mm = geometry.translation_distance(result.transform_flange_to_camera, truth) * 1e3
    error_deg = np.rad2deg(geometry.rotation_distance(result.transform_flange_to_camera, truth))
    assert error_mm < 3.0 and error_deg < 0.5, (method, error_mm, error_deg)
    assert 0.1 < result.residual_mm < 5.0  # the noise shows in the residual, and it is not zero
    exact = solve_hand_eye(*_synthetic_pairs(np.random.default_rng(1), 15, 0.0, 0.0)[:2], method)
    assert exact.residual_mm < 1e-3


def test_hand_eye_refuses_degenerate_pairs(tmp_path: Path) -> None:
    flange, target, _ = _synthetic_pairs(np.random.default_rng(2), 10, 0.0, 0.0)
    with pytest.raises(SourceError, match="at least 3"):
        solve_hand_eye(flange[:2], target[:2])
    translated = flange.copy()
    translated[:, :3, :3] = flange[0, :3, :3]
    with pytest.raises(SourceError, match="barely rotates"):
        solve_hand_eye(translated, target)
    one_axis = np.array(
        [geometry.compose(flange[0], geometry.from_rotation_vector(np.array([0, 0, a]))) for a in np.linspace(0, 1, 6)]
    )
    with pytest.raises(SourceError, match="same axis"):
        solve_hand_eye(one_axis, target[:6])
    pairs = tmp_path / "pairs.json"
    pairs.write_text(
        json.dumps(
            [{"flange_pose": g.tolist(), "target_pose": c.tolist()} for g, c in zip(flange, target, strict=True)]
        )
    )
    result, out, _ = calibrate(CalibrateConfig(pairs, method="all"))
    saved = json.loads(out.read_text())
    assert set(saved["all_methods"]) == {"tsai", "park", "horaud", "andreff", "daniilidis"}
    assert saved["method"] == result.method and np.array(saved["transform_flange_to_camera"]).shape == (4, 4)


BOARD_CONFIG = dict(board_cols=8, board_rows=5, square_size=0.03, intrinsics=(500.0, 500.0, 320.0, 240.0))


def _board_image(board_to_camera: np.ndarray, config: CalibrateConfig) -> np.ndarray:
    """A 640 x 480 RGB view of a 9 x 6-square (8 x 5 inner corners) 3 cm checkerboard at `board_to_camera`."""
    squares = np.kron(np.indices((6, 9)).sum(0) % 2, np.ones((60, 60))).astype(np.uint8) * 255
    board = np.pad(squares, 60, constant_values=255)  # a white margin of one square
    corners = np.array([[0, 0], [board.shape[1], 0], [board.shape[1], board.shape[0]], [0, board.shape[0]]], float)
    # The board frame's origin is the first inner corner: two squares in from the image's corner.
    local = (corners - 120.0) * (0.03 / 60)
    projected, _ = cv2.projectPoints(
        np.c_[local, np.zeros(4)],
        geometry.rotation_vector(board_to_camera),
        board_to_camera[:3, 3],
        config.camera_matrix,
        None,
    )
    homography = cv2.getPerspectiveTransform(corners.astype(np.float32), projected.reshape(4, 2).astype(np.float32))
    return np.repeat(cv2.warpPerspective(board, homography, (640, 480), borderValue=200)[..., None], 3, axis=-1)


def test_checkerboard_detection_recovers_the_board_pose() -> None:
    config = CalibrateConfig(Path("unused"), **BOARD_CONFIG)
    truth = geometry.from_rotation_vector(np.array([0.2, -0.15, 0.05]), np.array([-0.09, -0.05, 0.45]))
    found = detect_board(_board_image(truth, config), config)
    assert found is not None
    assert geometry.translation_distance(found, truth) < 3e-3
    assert np.rad2deg(geometry.rotation_distance(found, truth)) < 1.0
    assert detect_board(np.full((480, 640, 3), 128, np.uint8), config) is None


def test_calibrate_from_board_images_recovers_the_mount(tmp_path: Path) -> None:
    """End to end: images of a board from a camera on a moving flange, with poses.json, to T_cr."""
    camera_to_flange = geometry.from_rotation_vector(np.array([0.0, 0.0, 0.3]), np.array([0.05, 0.0, 0.02]))
    rng = np.random.default_rng(5)
    board_in_base = geometry.make_transform(np.eye(3), np.array([0.45, -0.1, 0.0]))
    records = []
    for k in range(12):
        view = geometry.from_rotation_vector(
            rng.uniform(-0.25, 0.25, 3), np.r_[-0.105, -0.06, 0.5] + rng.uniform(-0.02, 0.02, 3)
        )
        board_to_camera = view  # the board seen from the camera
        flange = geometry.compose(board_in_base, geometry.inverse(board_to_camera), geometry.inverse(camera_to_flange))
        name = f"{k:03d}.png"
        config = CalibrateConfig(tmp_path, **BOARD_CONFIG)
        cv2.imwrite(str(tmp_path / name), _board_image(board_to_camera, config)[..., ::-1])
        records.append({"image": name, "flange_pose": flange.tolist()})
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((480, 640, 3), 128, np.uint8))
    records.append({"image": "blank.png", "flange_pose": np.eye(4).tolist()})
    (tmp_path / "poses.json").write_text(json.dumps(records))
    result, out, notes = calibrate(CalibrateConfig(tmp_path, **BOARD_CONFIG))
    assert notes == ["blank.png: no checkerboard found, skipped"] and result.pairs == 12
    truth = geometry.inverse(camera_to_flange)
    assert geometry.translation_distance(result.transform_flange_to_camera, truth) < 3e-3
    assert np.rad2deg(geometry.rotation_distance(result.transform_flange_to_camera, truth)) < 0.5
    assert result.residual_mm < 3.0 and out == tmp_path / "hand_eye.json"


# --- the knob task on the simulated Panda (rotation actions) -------------------------------


def test_the_knob_task_refuses_camera_options_its_panda_camera_does_not_take() -> None:
    from lmls.envs.metaworld_tasks import make_sim_task
    from lmls.envs.sim_camera import SimCameraConfig

    with pytest.raises(ConfigError, match="task knob: its Panda wrist camera takes only --image-size; tilt"):
        make_sim_task("knob", SimCameraConfig(image_size=32, tilt=15.0))


def test_knob_expert_turns_the_knob_and_the_camera_executes_rotations(tmp_path: Path) -> None:
    from lmls.data.dataset import EpisodeDataset
    from lmls.envs.metaworld_tasks import make_sim_task
    from lmls.envs.sim_camera import SimCameraConfig
    from lmls.sources.collect import CollectConfig, collect

    with make_sim_task("knob", SimCameraConfig(image_size=32)) as task:
        for seed in (0, 1):
            step = task.reset(seed)
            assert not step.success
            for _ in range(task.spec.max_steps):
                step = task.step(task.expert_action(), render=False)
                if step.success:
                    break
            assert step.success and step.info["knob_error_deg"] < 8.0
        task.reset(2)
        before = task.camera_pose()
        turn = geometry.from_rotation_vector(np.array([0.0, 0.0, np.deg2rad(10.0)]), np.array([0.01, 0.0, 0.0]))
        step, _ = task.move_camera(turn, False)
        moved = geometry.relative_transform(before, step.camera_pose)
        assert np.rad2deg(geometry.rotation_distance(moved, turn)) < 1.0
        assert geometry.translation_distance(moved, turn) < 3e-3
    result = collect(
        CollectConfig(
            task="knob", episodes=2, out=tmp_path / "knob", camera=SimCameraConfig(image_size=32), progress=False
        )
    )
    assert result.kept == 2
    with EpisodeDataset(tmp_path / "knob") as ds:
        actions = ds.actions(0, "matrix")
        assert actions.shape[1] == 12
        rotations = geometry.rotation_angle(geometry.decode_action(actions, "matrix"))
        assert np.rad2deg(rotations.max()) > 5.0  # the wrist turns: rotation actions are in the data
    info = json.loads((tmp_path / "knob" / "meta" / "info.json").read_text())
    assert info["robot_type"] == "panda"
    # A matrix-encoded checkpoint drives the simulated Panda through `lmls run` and `lmls eval`.
    from lmls.cli import main
    from lmls.data.config import AugmentConfig
    from lmls.models.config import EncoderConfig
    from lmls.training.config import LMLSConfig, SamplerConfig
    from lmls.training.trainer import train

    train(
        flat_config(
            LMLSConfig,
            dataset=tmp_path / "knob",
            out=tmp_path / "run",
            epochs=1,
            batch_size=16,
            views=1,
            candidates=32,
            encoding="matrix",
            progress=False,
            cache_dir=tmp_path / "cache",
            augment=AugmentConfig(input_size=32),
            sampler=SamplerConfig(negatives=8),
            encoder=EncoderConfig(embedding_dim=16),
        )
    )
    out = tmp_path / "robot"
    args = ["run", str(tmp_path / "run"), "--robot", "sim-panda", "--sim-seed", "3", "--max-steps", "3"]
    assert main([*args, "--no-realtime", "--no-keys", "--out", str(out)]) == 0
    info = json.loads((out / "run_info.json").read_text())
    assert info["steps"] == 3 and set(info["outcome"]) == {"success", "knob_error_deg"}
    # the planner's options reach the controller: a stop distance every d is below ends the run at once
    stopped = tmp_path / "robot-stopped"
    assert main([*args, "--no-realtime", "--no-keys", "--stop-distance", "2", "--out", str(stopped)]) == 0
    assert json.loads((stopped / "run_info.json").read_text())["steps"] == 1
    assert (
        main(
            [
                "eval",
                str(tmp_path / "run"),
                "--task",
                "knob",
                "--episodes",
                "1",
                "--max-steps",
                "2",
                "--videos",
                "0",
                "--no-progress",
                "--out",
                str(tmp_path / "eval"),
            ]
        )
        == 0
    )
    record = json.loads((tmp_path / "eval" / "eval_info.json").read_text())["records"][0]
    assert "knob_error_deg" in record["final_info"]


def test_calibrate_command_writes_the_transform(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from lmls.cli import main

    flange, target, truth = _synthetic_pairs(np.random.default_rng(4), 8, 0.0, 0.0)
    pairs = tmp_path / "pairs.json"
    pairs.write_text(
        json.dumps(
            [{"flange_pose": g.tolist(), "target_pose": c.tolist()} for g, c in zip(flange, target, strict=True)]
        )
    )
    assert main(["calibrate", str(pairs), "--out", str(tmp_path / "he.json")]) == 0
    assert "T_cr by park from 8 pairs" in capsys.readouterr().out
    from lmls.robot.loop import load_hand_eye

    np.testing.assert_allclose(load_hand_eye(tmp_path / "he.json"), truth, atol=1e-6)
    assert main(["calibrate", str(pairs), "--board-cols", "8", "--board-rows", "6"]) == 2  # a symmetric board


def test_charuco_detection_recovers_the_board_pose() -> None:
    config = CalibrateConfig(
        Path("unused"), board="charuco", board_cols=6, board_rows=4, square_size=0.04, marker_size=0.03,
        intrinsics=(600.0, 600.0, 320.0, 240.0),
    )  # fmt: skip
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, config.aruco_dictionary))
    board = cv2.aruco.CharucoBoard((7, 5), 0.04, 0.03, dictionary)
    pixels_per_square = 80
    image = board.generateImage((7 * pixels_per_square, 5 * pixels_per_square), marginSize=0)
    truth = geometry.from_rotation_vector(np.array([0.25, 0.1, -0.1]), np.array([-0.12, -0.08, 0.55]))
    corners = np.array([[0, 0], [image.shape[1], 0], [image.shape[1], image.shape[0]], [0, image.shape[0]]], float)
    local = corners * (0.04 / pixels_per_square)  # OpenCV's ChArUco board frame: origin at the board's corner
    projected, _ = cv2.projectPoints(
        np.c_[local, np.zeros(4)], geometry.rotation_vector(truth), truth[:3, 3], config.camera_matrix, None
    )
    homography = cv2.getPerspectiveTransform(corners.astype(np.float32), projected.reshape(4, 2).astype(np.float32))
    view = cv2.warpPerspective(image, homography, (640, 480), borderValue=255)
    found = detect_board(np.repeat(view[..., None], 3, axis=-1), config)
    assert found is not None
    assert geometry.translation_distance(found, truth) < 3e-3
    assert np.rad2deg(geometry.rotation_distance(found, truth)) < 1.0
