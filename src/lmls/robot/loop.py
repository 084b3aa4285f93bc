"""`lmls run CHECKPOINT --robot NAME`: a controller driving an arm, within safety limits.

At every control tick (5 Hz, the paper's rate) the loop reads the wrist camera
and the flange pose, asks the controller for an action, and turns it into joint
set-points:

    camera motion T_c  ->  flange motion T_r = T_cr^-1 T_c T_cr   (lmls.geometry)
    target = commanded flange pose @ T_r  ->  SafetyFilter.filter_pose
    joints = IK(target) from the last commanded joints (mink)  ->  SafetyFilter.filter_joints
    set-points = linear interpolation to `joints` at 100 Hz over one control period

The commanded pose is the forward kinematics of the last queued set-point: a
position-controlled arm lags its set-points a little, and basing each motion on
the measured pose would shorten every step by that lag. A set-point thread sends
the set-points at their deadlines and records how late each one was. Every
set-point is checked again just before it is sent (`SafetyFilter.check_setpoint`);
the e-stop (Ctrl-C, space, q or Esc) stops the arm at the next set-point.
`--no-realtime` (simulated arms only) runs as fast as the computer can and
reports no timing.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from lmls import geometry
from lmls.arm.motion import plan_step, setpoints
from lmls.arm.protocol import Camera, Robot, RobotError
from lmls.arm.safety import EStop, SafetyFilter, SafetyLimits
from lmls.atomic import write_text
from lmls.config_io import config_to_dict, save_config
from lmls.control.config import PlannerConfig, PolicyConfig
from lmls.errors import ConfigError, LmlsError
from lmls.registry import Registry

__all__ = ["ROBOTS", "RobotSetup", "RunConfig", "RunResult", "SetpointStreamer", "drive", "run_robot", "timing_summary"]

log = logging.getLogger("lmls.robot")


@dataclass
class RobotSetup:
    """What an adapter provides: the arm, its camera, its kinematics model and (sim) the true hand-eye."""

    robot: Robot
    camera: Camera
    kinematics_model: Any
    """MjModel with the arm's joints and flange site (lmls.arm.panda_scene names)."""
    hand_eye: np.ndarray | None = None
    """T_cr known without calibration (simulated arms), else None."""
    close: Callable[[], None] = lambda: None
    realtime_only: bool = False
    """A real arm: --no-realtime is refused."""
    goal: np.ndarray | None = None
    """A goal image the adapter renders itself (simulated arms), used when no --goal is given."""
    outcome: Callable[[], dict[str, object]] | None = None
    """Simulated arms: whether the task was achieved, read after the run."""
    solved: Callable[[], bool] | None = None
    """Simulated arms: whether the task is solved now; the run stops there, as `lmls eval` does."""


def _sim_panda(config: RunConfig) -> RobotSetup:
    """The knob scene from `sim_seed`'s start; without --goal, the goal image is the scripted expert's end view."""
    from lmls.envs.panda_knob import KnobTask
    from lmls.envs.sim_camera import SimCameraConfig

    task = KnobTask("knob", SimCameraConfig(image_size=config.image_size), setpoint_hz=config.setpoint_hz)
    goal = None
    if config.goal is None:
        goal, solved = task.expert_goal(config.sim_seed, task.spec.max_steps)
        if not solved:
            task.close()
            raise RobotError(f"the scripted knob expert did not solve start {config.sim_seed}; pick another --sim-seed")
    task.reset(config.sim_seed)
    arm = task.arm

    def outcome() -> dict[str, object]:
        return {"success": task.success(), "knob_error_deg": task.knob_error_deg()}

    return RobotSetup(arm, arm, arm.model, arm.hand_eye(), task.close, goal=goal, outcome=outcome, solved=task.success)


def _franka(config: RunConfig) -> RobotSetup:
    from lmls.arm.panda_scene import PandaSceneConfig, build_panda
    from lmls.robot.franka import FrankyRobot, OpenCVCamera

    if config.robot_host is None:
        raise ConfigError("--robot franka needs --robot-host (the arm's FCI address, e.g. 172.16.0.2)")
    camera = OpenCVCamera(config.camera, config.image_size)  # before connecting: a missing camera moves nothing
    robot = FrankyRobot(config.robot_host)
    model = build_panda(PandaSceneConfig(with_knob=False))
    return RobotSetup(robot, camera, model, None, camera.close, realtime_only=True)


ROBOTS: Registry[Callable[[Any], RobotSetup]] = Registry("robot")
ROBOTS.add("sim-panda", _sim_panda)
ROBOTS.add("franka", _franka)


@dataclass
class RunConfig:
    """Run a checkpoint's controller on an arm towards a goal image, within safety limits."""

    checkpoint: Annotated[Path, tyro.conf.Positional]
    """Checkpoint folder, or a run folder (its checkpoints/last)."""
    goal: Path | None = None
    """Goal image (PNG or JPEG), from the wrist camera, resized to the checkpoint's image size
    (sim-panda without one: the scripted knob expert's final view from --sim-seed's start)."""
    robot: str = "sim-panda"
    """Arm adapter: sim-panda (MuJoCo Franka Panda with a wrist camera) or franka (franky-control)."""
    robot_host: str | None = None
    """franka: the arm's FCI address."""
    camera: str = "0"
    """franka: the wrist camera, an OpenCV device index or stream URL."""
    hand_eye: Path | None = None
    """JSON from `lmls calibrate` holding T_cr (default for sim-panda: the simulated mount's true one)."""
    controller: str | None = None
    """None: the checkpoint's method; random: random training actions."""
    control_hz: float = 5.0
    """Controller rate, Hz (the paper's)."""
    setpoint_hz: float = 100.0
    """Joint set-point rate, Hz."""
    max_steps: int = 100
    """Control steps before the run stops."""
    realtime: bool = True
    """Send set-points at their wall-clock deadlines (False: simulated arms only, as fast as possible)."""
    settle_s: float = 0.0
    """Blocking steps: after each step's set-points, hold the target this long and take the next image only
    then (0: the paper's streaming 5 Hz loop; match how the demonstrations were executed)."""
    sim_seed: int = 1000
    """sim-panda: the knob task's start (knob angle, goal turn, hand offset) drawn from this seed."""
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    """Safety limits (workspace box, keep-out height, per-step motion, joint speed, clamp or refuse)."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """How the controller decides, as in `lmls eval`: the LMLS planner's candidates and stop test, and for every
    method the gripper threshold and patience, the step size and how the trunk runs."""
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    """IBC's inference settings, as in `lmls eval`."""
    out: Path | None = None
    """Output folder for run_info.json and the config (default: <run>/robot-<robot>)."""
    keys: bool = True
    """Trip the e-stop on space, q or Esc when run from a terminal (Ctrl-C always trips it)."""

    # Faults: what stops the arm, and when
    camera_timeout_s: float = 1.0
    """Seconds to wait for a camera frame; a camera silent this long (or failing) stops the arm and the run."""
    stale_s: float = 1.0
    """Real time: an action that comes more than this many seconds after its image was taken answers an old view
    and is dropped (the arm holds its last target) rather than sent."""
    max_unreachable: int = 5
    """Consecutive steps whose target the arm cannot reach (IK fails or the limits refuse it) before the run
    stops; the arm holds meanwhile."""

    def __post_init__(self) -> None:
        ROBOTS.get(self.robot)
        if self.control_hz <= 0 or self.setpoint_hz < self.control_hz:
            raise ConfigError(
                f"control_hz must be > 0 and setpoint_hz >= control_hz, got {self.control_hz}, {self.setpoint_hz}"
            )
        if self.max_steps < 1:
            raise ConfigError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.settle_s < 0:
            raise ConfigError(f"settle_s must be >= 0 seconds, got {self.settle_s}")
        if self.camera_timeout_s <= 0 or self.stale_s <= 0 or self.max_unreachable < 1:
            raise ConfigError(
                f"camera_timeout_s and stale_s must be > 0 seconds and max_unreachable >= 1, got "
                f"{self.camera_timeout_s}, {self.stale_s} and {self.max_unreachable}"
            )

    @property
    def setpoints_per_step(self) -> int:
        return max(1, round(self.setpoint_hz / self.control_hz))

    @property
    def image_size(self) -> int:
        """The checkpoint's image side, pixels (the camera is rendered or resized to it)."""
        from lmls.models.checkpoint import load_checkpoint_config

        return int(load_checkpoint_config(self.checkpoint)["model"]["image_shape"][0])


@dataclass
class RunResult:
    """What a run did."""

    steps: int
    """Control steps taken."""
    stopped_by: str
    """done (the controller judged the goal reached), solved (a simulated task), max_steps, e-stop, error (the
    set-point thread), controller (it raised), camera (no frame) or unreachable (max_unreachable steps in a row)."""
    safety_events: int
    timing: dict[str, float]
    out: Path
    outcome: dict[str, object] | None = None
    """Simulated arms: the task's success and error after the run."""


class SetpointStreamer:
    """Sends queued joint set-points to the robot, each checked by the safety filter first.

    Real time: queued set-points are waypoints of a time-parametrised path, one period
    apart, starting when they are queued (or when the path queued before them ends).
    A thread wakes at absolute deadlines every period and sends the path's position *at
    that moment*, holding the last waypoint once the path is done. A late wake-up
    therefore never bursts through missed waypoints: the arm stays on the path's
    schedule, and the speed check uses the real time since the previous set-point.
    Lateness of every wake-up is recorded; a wake-up more than a period late
    re-anchors the clock (an overrun). Otherwise `drain()` sends every queued waypoint
    in order, one simulated period apart.
    """

    def __init__(self, robot: Robot, safety: SafetyFilter, period: float, estop: EStop, start: np.ndarray) -> None:
        self.robot = robot
        self.safety = safety
        self.period = period
        self.estop = estop
        self.last_sent = np.asarray(start, dtype=np.float64)
        self.last_queued = self.last_sent.copy()
        self._times: list[float] = []
        self._points: list[np.ndarray] = []
        self._anchor: tuple[float, np.ndarray] = (0.0, self.last_sent)
        """(time, position) the path runs from: the last waypoint passed, or where it was when queued."""
        self._lock = threading.Lock()
        self.realtime = False
        self.lateness: list[float] = []
        """Seconds each wake-up went out after its deadline (real time only)."""
        self.holds = 0
        """Periods with the path finished, the last set-point held."""
        self.overruns = 0
        """Wake-ups more than a period late, after which the clock was re-anchored."""
        self.error: BaseException | None = None
        self.last_send_at = float("-inf")
        """perf_counter() of the newest set-point sent."""
        self.sent_after_trip = 0
        """Set-points that went out with the e-stop already tripped."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def queue(self, setpoints: np.ndarray) -> None:
        """Appends waypoints, one period apart, after the path queued so far (or from now, from where it ended)."""
        with self._lock:
            if not self._points:
                now = time.perf_counter() if self.realtime else 0.0
                self._anchor = (max(now, self._anchor[0]), self.last_queued)
            start = self._times[-1] if self._times else self._anchor[0]
            for k, setpoint in enumerate(setpoints, start=1):
                self._times.append(start + k * self.period)
                self._points.append(np.asarray(setpoint, dtype=np.float64))
        if len(setpoints):
            self.last_queued = np.asarray(setpoints[-1], dtype=np.float64)

    def pending(self) -> int:
        """Waypoints not yet reached."""
        with self._lock:
            return len(self._points)

    def _position(self, now: float) -> np.ndarray | None:
        """Where the path is at `now`: between the last waypoint passed and the next; None once it is finished
        and its end has been sent."""
        with self._lock:
            while self._times and self._times[0] <= now:
                self._anchor = (self._times.pop(0), self._points.pop(0))
            start_time, start = self._anchor
            if not self._points:
                return None if np.array_equal(start, self.last_sent) else start
            fraction = (now - start_time) / max(self._times[0] - start_time, 1e-9)
            return start + (self._points[0] - start) * min(max(fraction, 0.0), 1.0)

    def _send(self, setpoint: np.ndarray, elapsed: float) -> None:
        if self.estop.tripped:  # checked again just before sending: a trip while waiting sends nothing more
            return
        self.safety.check_setpoint(self.last_sent, setpoint, elapsed)
        if self.estop.tripped:
            self.sent_after_trip += 1  # only a trip in the instant between the check and here
        self.robot.send_joint_setpoint(setpoint)
        self.last_sent = setpoint
        self.last_send_at = time.perf_counter()

    def drain(self) -> None:
        while self._points and not self.estop.tripped:
            with self._lock:
                self._anchor = (self._times.pop(0), self._points.pop(0))
            self._send(self._anchor[1], self.period)

    def start(self) -> None:
        self.realtime = True
        self._thread = threading.Thread(target=self._run, name="lmls-setpoints", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        deadline = sent_at = time.perf_counter()
        try:
            while not self._stop.is_set() and not self.estop.tripped:
                deadline += self.period
                wait = deadline - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                now = time.perf_counter()
                self.lateness.append(max(0.0, now - deadline))
                if now - deadline > self.period:
                    self.overruns += 1
                    deadline = now
                position = self._position(now)
                if position is None:
                    self.holds += 1
                    position = self.last_sent
                self._send(position, max(now - sent_at, 1e-6))
                sent_at = now
        except BaseException as err:  # a violation or a robot fault: stop the arm, report to the loop
            self.error = err
            self.estop.trip(f"set-point thread: {err}")

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


def timing_summary(
    lateness: list[float], period: float, control_late: list[float], compute: list[float]
) -> dict[str, float]:
    """Jitter and missed deadlines of the set-point and control loops, milliseconds and counts.

    A set-point misses its deadline when it goes out more than half a period late;
    a control step misses when its computation takes longer than the control period.
    """
    late = np.asarray(lateness, dtype=np.float64) * 1e3
    control = np.asarray(control_late, dtype=np.float64) * 1e3
    compute_ms = np.asarray(compute, dtype=np.float64) * 1e3

    def stats(values: np.ndarray, prefix: str) -> dict[str, float]:
        if values.size == 0:
            return {}
        return {
            f"{prefix}_mean_ms": float(values.mean()),
            f"{prefix}_p50_ms": float(np.percentile(values, 50)),
            f"{prefix}_p99_ms": float(np.percentile(values, 99)),
            f"{prefix}_max_ms": float(values.max()),
        }

    return {
        "setpoints": int(late.size),
        "setpoint_missed": int(np.sum(late > period * 1e3 / 2)),
        **stats(late, "setpoint_lateness"),
        **stats(control, "control_lateness"),
        **stats(compute_ms, "control_compute"),
    }


def _load_goal(path: Path, size: int) -> np.ndarray:
    import av  # noqa: F401 - PyAV is a dependency anyway; images go through OpenCV
    import cv2

    if not Path(path).is_file():
        raise LmlsError(f"{path}: no such goal image")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise LmlsError(f"{path}: cannot read the goal image (PNG or JPEG expected)")
    if image.shape[:2] != (size, size):
        image = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def load_hand_eye(path: Path) -> np.ndarray:
    """T_cr from a `lmls calibrate` JSON (key transform_flange_to_camera)."""
    try:
        record = json.loads(Path(path).read_text())
        return geometry.check_se3(np.asarray(record["transform_flange_to_camera"], dtype=np.float64), str(path))
    except (OSError, KeyError, ValueError, TypeError) as err:
        raise LmlsError(f"{path}: not a `lmls calibrate` result with transform_flange_to_camera ({err})") from None


def run_robot(config: RunConfig) -> RunResult:
    """Loads the checkpoint's controller, the goal image and the arm, then `drive`s it."""
    from lmls.control.loading import load_controller

    goal = _load_goal(config.goal, config.image_size) if config.goal is not None else None
    controller = load_controller(config.checkpoint, config.controller, config.planner, config.policy)
    setup = ROBOTS.get(config.robot)(config)
    goal = goal if goal is not None else setup.goal
    if goal is None:
        setup.close()
        raise ConfigError(f"--robot {config.robot} needs --goal (a goal image from its wrist camera)")
    out = config.out or (config.checkpoint.parent / f"robot-{config.robot}")
    return drive(config, controller, setup, goal, out)


def drive(config: RunConfig, controller: Any, setup: RobotSetup, goal: np.ndarray, out: Path) -> RunResult:
    """Runs `controller` on `setup`'s arm towards `goal` until done, max_steps or the e-stop; writes run_info.json.
    The setup is closed afterwards, whatever happens."""
    try:
        return _drive(config, controller, setup, goal, out)
    finally:
        setup.close()


def _drive(config: RunConfig, controller: Any, setup: RobotSetup, goal: np.ndarray, out: Path) -> RunResult:
    from lmls.arm.kinematics import ArmKinematics
    from lmls.arm.panda_scene import ARM_JOINTS, FLANGE_SITE

    if setup.realtime_only and not config.realtime:
        raise ConfigError(f"--no-realtime is for simulated arms; {config.robot} is a real one")
    hand_eye = load_hand_eye(config.hand_eye) if config.hand_eye is not None else setup.hand_eye
    if hand_eye is None:
        raise ConfigError(f"--robot {config.robot} needs --hand-eye (run `lmls calibrate` first)")
    robot = setup.robot
    kinematics = ArmKinematics(setup.kinematics_model, ARM_JOINTS, FLANGE_SITE)
    safety = SafetyFilter(config.limits, robot.joint_lower, robot.joint_upper)
    safety.check_start(kinematics.forward(robot.joint_positions()))
    out.mkdir(parents=True, exist_ok=True)
    save_config(out / "run_config.json", "run", config)
    period = 1.0 / config.setpoint_hz
    control_period = 1.0 / config.control_hz
    records: list[dict[str, object]] = []
    control_late: list[float] = []
    compute: list[float] = []
    stopped_by = "max_steps"
    stopped_at = float("nan")
    fault = ""
    unreachable = 0
    gripper: bool | None = None
    finished = False
    controller.reset(0)
    switch_interval = sys.getswitchinterval()
    if config.realtime:
        sys.setswitchinterval(min(switch_interval, period / 10))  # the set-point thread gets the GIL promptly
    with EStop(keys=config.keys) as estop:
        streamer = SetpointStreamer(robot, safety, period, estop, robot.joint_positions())
        if config.realtime:
            streamer.start()
        started = time.perf_counter()
        try:
            tick = started
            for _ in range(config.max_steps):
                if config.realtime:
                    estop.wait(tick - time.perf_counter())  # wakes at once on a trip
                    control_late.append(max(0.0, time.perf_counter() - tick))
                if estop.tripped:
                    break
                began = time.perf_counter()
                try:
                    record = _control_step(controller, setup, kinematics, safety, streamer, goal, hand_eye, config)
                except _Fault as err:  # the camera or the controller failed: stop the arm here
                    stopped_by, fault = err.kind, str(err)
                    estop.trip(f"{err.kind}: {err}")
                    break
                compute.append(time.perf_counter() - began)
                unreachable = unreachable + 1 if record.get("unreachable") else 0
                if unreachable >= config.max_unreachable:
                    records.append({k: v for k, v in record.items() if k != "gripper_close"})
                    stopped_by = "unreachable"
                    fault = f"{unreachable} steps in a row had no reachable target"
                    estop.trip(f"unreachable: {fault}")
                    break
                close = record.pop("gripper_close")
                if close is not None and close != gripper:
                    robot.set_gripper(bool(close))
                    gripper = bool(close)
                records.append(record)
                if not config.realtime:
                    streamer.drain()
                if record["done"]:
                    stopped_by = "done"
                    break
                if setup.solved is not None and setup.solved():
                    stopped_by = "solved"
                    break
                tick += control_period
                if config.settle_s > 0:  # blocking: the next image once this step's motion has finished
                    while config.realtime and streamer.pending() and not estop.tripped:
                        time.sleep(period / 2)
                    tick = max(tick, time.perf_counter())
            while config.realtime and streamer.pending() and not estop.wait(period):
                pass
            finished = not estop.tripped
        finally:
            streamer.close()
            if (
                not finished
            ):  # e-stop, a fault or an exception: stop where the arm is (else it holds its last set-point)
                robot.stop()
                stopped_at = time.perf_counter()
            sys.setswitchinterval(switch_interval)
    if estop.tripped and not fault:
        stopped_by = "error" if streamer.error is not None else "e-stop"
    outcome = setup.outcome() if setup.outcome is not None else None
    timing = timing_summary(streamer.lateness, period, control_late, compute) if config.realtime else {}
    timing["holds"] = streamer.holds
    timing["overruns"] = streamer.overruns
    info = {
        "config": config_to_dict(config),
        "stopped_by": stopped_by,
        "estop_reason": estop.reason,
        "fault": fault,
        # from the e-stop (or a fault) tripping to the last set-point sent after it (0: none was sent after it)
        "estop_latency_ms": 1000.0 * max(0.0, streamer.last_send_at - estop.tripped_at) if estop.tripped else None,
        # from the trip to the arm's stop command (the loop notices a trip at once, or once a step's act() returns)
        "setpoints_after_estop": streamer.sent_after_trip,
        "estop_to_stop_ms": 1000.0 * (stopped_at - estop.tripped_at) if estop.tripped else None,
        "steps": len(records),
        "timing": timing,
        "safety_events": [e.as_dict() for e in safety.events],
        "steps_detail": records,
        "hand_eye": hand_eye.tolist(),
        "outcome": outcome,
    }
    write_text(out / "run_info.json", json.dumps(info, indent=2) + "\n")
    if stopped_by == "error":
        raise RobotError(f"the set-point thread stopped the arm: {streamer.error}; see {out / 'run_info.json'}")
    if stopped_by in ("controller", "camera"):
        raise RobotError(f"the arm was stopped: {stopped_by}: {fault}; see {out / 'run_info.json'}")
    return RunResult(len(records), stopped_by, len(safety.events), timing, out, outcome)


class _Fault(Exception):
    """The camera or the controller failed mid-run; `kind` names which."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def _read_frame(camera: Camera, timeout: float) -> np.ndarray:
    """The camera's next frame, or _Fault when it raises, returns nothing or is silent for `timeout` seconds (the
    read is left to finish in its thread; the arm is stopped meanwhile). A `thread_bound` camera is read here."""
    result: dict[str, object] = {}
    if getattr(camera, "thread_bound", False):  # a rendered camera (its GL context is this thread's): it cannot stall
        try:
            result["frame"] = camera.read()
        except Exception as err:
            raise _Fault("camera", f"{type(err).__name__}: {err}") from err

    def read() -> None:
        try:
            result["frame"] = camera.read()
        except Exception as err:  # a camera adapter's own failure
            result["error"] = err

    if "frame" not in result:
        reader = threading.Thread(target=read, name="lmls-camera", daemon=True)
        reader.start()
        reader.join(timeout)
        if reader.is_alive():
            raise _Fault("camera", f"no frame within camera_timeout_s = {timeout} s")
    if "error" in result:
        error = result["error"]
        raise _Fault("camera", f"{type(error).__name__}: {error}")
    frame = result.get("frame")
    if not isinstance(frame, np.ndarray) or frame.ndim != 3:
        raise _Fault("camera", f"returned {type(frame).__name__}, not an H x W x 3 image")
    return frame


def _control_step(
    controller: Any,
    setup: RobotSetup,
    kinematics: Any,
    safety: SafetyFilter,
    streamer: SetpointStreamer,
    goal: np.ndarray,
    hand_eye: np.ndarray,
    config: RunConfig,
) -> dict[str, object]:
    """One control tick: image -> action -> safe target -> IK -> queued set-points. Returns its record; raises
    _Fault when the camera gives no frame or the controller fails."""
    image = _read_frame(setup.camera, config.camera_timeout_s)
    seen = time.perf_counter()
    start = streamer.last_queued
    pose = kinematics.forward(start)  # the commanded flange pose: a position-controlled arm is heading there
    try:
        action = controller.act(image, goal)
    except Exception as err:
        raise _Fault("controller", f"{type(err).__name__}: {err}") from err
    latency = time.perf_counter() - seen
    record: dict[str, object] = {"done": bool(action.done), "gripper_close": action.gripper_close, "sent": False}
    record.update({k: float(v) for k, v in action.info.items() if isinstance(v, int | float)})
    if action.done:
        return record
    if config.realtime and latency > config.stale_s:
        log.warning(
            "an action came %.2f s after its image (stale_s %.2f): dropped, the arm holds", latency, config.stale_s
        )
        record.update(stale=True, gripper_close=None, action_latency_s=round(latency, 4))
        return record
    motion = geometry.camera_motion_to_robot_motion(action.motion, hand_eye)
    step = plan_step(safety, kinematics, start, pose, geometry.compose(pose, motion), 1.0 / config.control_hz)
    record["clamped"] = step.clamped
    if step.unreachable is not None:
        log.warning("%s", step.unreachable)
        record["unreachable"] = True
    if step.joints is None:
        return record
    hold = round(config.settle_s * config.setpoint_hz)
    streamer.queue(setpoints(start, step.joints, config.setpoints_per_step, hold))
    record["sent"] = True
    record["target_xyz"] = np.round(step.pose[:3, 3], 5).tolist()
    return record
