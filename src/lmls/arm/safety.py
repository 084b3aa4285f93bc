"""Safety limits between a controller and an arm: nothing outside them is ever sent.

Every target the run loop derives from an action passes two filters before it
reaches the robot:

1. `SafetyFilter.filter_pose` on the flange's target pose: finite and rigid, at
   most `max_translation` and `max_rotation_deg` from the pose the image was taken
   at, inside the workspace box and above the keep-out height (the authors
   clamped the arm's height). Out-of-limit targets are clamped (the default) or
   refused, per `SafetyLimits.on_violation`; either way the event is logged.
2. `SafetyFilter.filter_joints` on the IK solution: inside the joint limits (a
   solution outside is always refused), and reached within one control period
   at no more than `max_joint_velocity` (clamped along the joint-space segment,
   or refused).

`SafetyFilter.check_setpoint` is the last line: every 100 Hz set-point is
checked against the joint limits and velocity just before it is sent, and a
violation raises `SafetyViolation` instead of sending. `EStop` stops the arm on
Ctrl-C or a key.
"""

from __future__ import annotations

import enum
import logging
import os
import select
import signal
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from lmls import geometry
from lmls.arm.protocol import SafetyViolation
from lmls.errors import ConfigError

__all__ = ["EStop", "JointVerdict", "OnViolation", "PoseVerdict", "SafetyEvent", "SafetyFilter", "SafetyLimits"]

log = logging.getLogger("lmls.arm.safety")


class OnViolation(str, enum.Enum):
    """What happens to a command outside the limits."""

    CLAMP = "clamp"
    """Shorten or move it to the nearest command inside the limits, and log it."""
    REFUSE = "refuse"
    """Send nothing for this step (the arm holds), and log it."""


@dataclass
class SafetyLimits:
    """Limits on what the run loop may command (robot base frame, metres)."""

    # Workspace
    workspace_min: tuple[float, float, float] = (0.25, -0.35, 0.0)
    """Lower corner of the box the flange must stay in: x, y, z in metres, robot base frame."""
    workspace_max: tuple[float, float, float] = (0.80, 0.35, 0.70)
    """Upper corner of the workspace box: x, y, z in metres, robot base frame."""
    min_height: float = 0.02
    """Keep-out height: the flange never goes below this z (metres, base frame; the authors clamped z)."""
    # Per step
    max_translation: float = 0.05
    """Largest flange translation per controller step, metres (the authors' robot moved 4 cm)."""
    max_rotation_deg: float = 20.0
    """Largest flange rotation per controller step, degrees."""
    max_joint_velocity: float = 1.0
    """Largest joint speed, rad/s, every joint (the Panda's own limits are 2.2-2.6 rad/s)."""
    on_violation: OnViolation = OnViolation.CLAMP
    """clamp: shorten or move an out-of-limit command to the limit; refuse: send nothing that step."""

    def __post_init__(self) -> None:
        low, high = np.asarray(self.workspace_min, float), np.asarray(self.workspace_max, float)
        if low.shape != (3,) or high.shape != (3,) or not np.all(np.isfinite(np.r_[low, high])):
            raise ConfigError("workspace_min and workspace_max must be three finite numbers each (metres)")
        if np.any(low >= high):
            raise ConfigError(
                f"workspace_min {[float(v) for v in low]} must be below workspace_max {[float(v) for v in high]} "
                "on every axis (metres)"
            )
        if not low[2] <= self.min_height < high[2]:
            raise ConfigError(f"min_height {self.min_height} must lie in the workspace's z range [{low[2]}, {high[2]})")
        for name in ("max_translation", "max_rotation_deg", "max_joint_velocity"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number, got {value}")
        self.on_violation = OnViolation(self.on_violation)

    @property
    def box_min(self) -> np.ndarray:
        """Lower corner of the allowed flange positions, keep-out height included."""
        low = np.asarray(self.workspace_min, dtype=np.float64).copy()
        low[2] = max(low[2], self.min_height)
        return low

    @property
    def box_max(self) -> np.ndarray:
        return np.asarray(self.workspace_max, dtype=np.float64)

    @property
    def max_rotation(self) -> float:
        """`max_rotation_deg` in radians."""
        return float(np.deg2rad(self.max_rotation_deg))


@dataclass
class SafetyEvent:
    """One limit a command broke, and what was done about it."""

    limit: str
    """Which limit: translation, rotation, workspace, not_rigid, joint_limits, joint_velocity, start."""
    action: str
    """clamped or refused."""
    detail: str
    """Numbers: what was asked and what the limit is."""

    def as_dict(self) -> dict[str, str]:
        return {"limit": self.limit, "action": self.action, "detail": self.detail}


@dataclass
class PoseVerdict:
    """The pose to command (None: refused) and the limits that were hit."""

    pose: np.ndarray | None
    events: list[SafetyEvent] = field(default_factory=list)


@dataclass
class JointVerdict:
    """The joint target to command (None: refused) and the limits that were hit."""

    joints: np.ndarray | None
    events: list[SafetyEvent] = field(default_factory=list)


class SafetyFilter:
    """Checks, clamps or refuses commands against `SafetyLimits` and the robot's joint limits."""

    def __init__(
        self, limits: SafetyLimits, joint_lower: np.ndarray, joint_upper: np.ndarray, log_events: bool = True
    ) -> None:
        self.limits = limits
        self.log_events = log_events
        """Log every event as a warning (the run loop); a simulated task's own limits stay quiet."""
        self.joint_lower = np.asarray(joint_lower, dtype=np.float64)
        self.joint_upper = np.asarray(joint_upper, dtype=np.float64)
        self.events: list[SafetyEvent] = []
        """Every event so far, in order (the run loop writes them to run_info.json)."""

    # --- poses -----------------------------------------------------------------------------

    def check_start(self, pose: np.ndarray) -> None:
        """Raises SafetyViolation unless the arm starts inside the workspace (the loop never moves it otherwise)."""
        position = np.asarray(pose, dtype=np.float64)[:3, 3]
        if not np.all(np.isfinite(position)):
            raise SafetyViolation("the robot reports a non-finite flange pose; not moving")
        if np.any(position < self.limits.box_min - 1e-9) or np.any(position > self.limits.box_max + 1e-9):
            raise SafetyViolation(
                f"the flange starts at {np.round(position, 3).tolist()} m, outside the workspace "
                f"{self.limits.box_min.round(3).tolist()} - {self.limits.box_max.round(3).tolist()} "
                "(min_height included); move it inside by hand or widen --workspace-min/--workspace-max"
            )

    def filter_pose(self, current: np.ndarray, target: np.ndarray) -> PoseVerdict:
        """The flange target to command from `current` (the pose the image was taken at), or None."""
        limits = self.limits
        events: list[SafetyEvent] = []
        target = np.asarray(target, dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore"):  # adversarial inputs (1e300) must not warn
            rigid = target.shape == (4, 4) and np.all(np.isfinite(target)) and geometry.is_se3(target, atol=1e-4)
        if not rigid:
            event = SafetyEvent("not_rigid", "refused", "target is not a finite rigid transform")
            return self._verdict(PoseVerdict(None, [event]))
        step = geometry.relative_transform(current, target)
        length = float(np.linalg.norm(step[:3, 3]))
        angle = float(geometry.rotation_angle(step))
        refuse = limits.on_violation is OnViolation.REFUSE
        action = "refused" if refuse else "clamped"
        if length > limits.max_translation + 1e-12:
            events.append(SafetyEvent("translation", action, f"{length:.4f} m > {limits.max_translation} m per step"))
        if angle > limits.max_rotation + 1e-12:
            events.append(
                SafetyEvent("rotation", action, f"{np.rad2deg(angle):.2f} deg > {limits.max_rotation_deg} deg per step")
            )
        if events and refuse:
            return self._verdict(PoseVerdict(None, events))
        if events:
            step = geometry.clamp_motion(step, limits.max_translation, limits.max_rotation)
            target = geometry.compose(current, step)
        position = target[:3, 3]
        inside = np.clip(position, limits.box_min, limits.box_max)
        if not np.allclose(inside, position, rtol=0.0, atol=1e-12):
            events.append(
                SafetyEvent(
                    "workspace",
                    action,
                    f"position {np.round(position, 4).tolist()} outside "
                    f"{limits.box_min.round(3).tolist()} - {limits.box_max.round(3).tolist()}",
                )
            )
            if refuse:
                return self._verdict(PoseVerdict(None, events))
            target = geometry.with_translation(target, inside)
        return self._verdict(PoseVerdict(target, events))

    # --- joints ----------------------------------------------------------------------------

    def filter_joints(self, start: np.ndarray, target: np.ndarray, duration: float) -> JointVerdict:
        """The joint target to move to from `start` over `duration` seconds, or None."""
        start = np.asarray(start, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        if target.shape != start.shape or not np.all(np.isfinite(target)):
            event = SafetyEvent("joint_limits", "refused", "non-finite joint target")
            return self._verdict(JointVerdict(None, [event]))
        outside = (target < self.joint_lower - 1e-9) | (target > self.joint_upper + 1e-9)
        if np.any(outside):
            joints = np.flatnonzero(outside).tolist()
            return self._verdict(
                JointVerdict(None, [SafetyEvent("joint_limits", "refused", f"joints {joints} outside their limits")])
            )
        speed = float(np.max(np.abs(target - start))) / duration
        limit = self.limits.max_joint_velocity
        if speed <= limit + 1e-12:
            return JointVerdict(target)
        refuse = self.limits.on_violation is OnViolation.REFUSE
        event = SafetyEvent("joint_velocity", "refused" if refuse else "clamped", f"{speed:.3f} rad/s > {limit} rad/s")
        if refuse:
            return self._verdict(JointVerdict(None, [event]))
        return self._verdict(JointVerdict(start + (target - start) * (limit / speed), [event]))

    def check_setpoint(self, previous: np.ndarray, setpoint: np.ndarray, period: float) -> None:
        """Raises SafetyViolation unless one set-point, `period` seconds after `previous`, is within limits."""
        setpoint = np.asarray(setpoint, dtype=np.float64)
        if setpoint.shape != self.joint_lower.shape or not np.all(np.isfinite(setpoint)):
            raise SafetyViolation(f"set-point {setpoint.tolist()} is not {self.joint_lower.shape[0]} finite numbers")
        if np.any(setpoint < self.joint_lower - 1e-9) or np.any(setpoint > self.joint_upper + 1e-9):
            raise SafetyViolation(f"set-point {np.round(setpoint, 4).tolist()} is outside the joint limits")
        speed = float(np.max(np.abs(setpoint - np.asarray(previous, dtype=np.float64)))) / period
        if speed > self.limits.max_joint_velocity * (1 + 1e-6) + 1e-9:
            raise SafetyViolation(
                f"set-point needs {speed:.3f} rad/s > max_joint_velocity {self.limits.max_joint_velocity} rad/s"
            )

    def _verdict(self, verdict: PoseVerdict | JointVerdict) -> PoseVerdict | JointVerdict:
        for event in verdict.events if self.log_events else ():
            log.warning("safety: %s %s (%s)", event.limit, event.action, event.detail)
        self.events.extend(verdict.events)
        return verdict


class EStop:
    """An emergency stop: Ctrl-C (SIGINT) and, on a terminal, space, q or Esc trip it.

    Use as a context manager around the loop; check `tripped` at every set-point.
    A tripped e-stop stays tripped. Outside the main thread or without a
    terminal, only `trip()` (and SIGINT where it can be installed) trips it.
    """

    KEYS = (" ", "q", "\x1b")

    def __init__(self, keys: bool = True) -> None:
        self._event = threading.Event()
        self.reason = ""
        self.tripped_at = float("inf")
        """perf_counter() when it first tripped."""
        self._keys = keys
        self._previous_handler: object = None
        self._reader: threading.Thread | None = None
        self._terminal: list | None = None
        self._closing = threading.Event()

    @property
    def tripped(self) -> bool:
        return self._event.is_set()

    def wait(self, seconds: float) -> bool:
        """Sleeps up to `seconds`, waking at once if the e-stop trips; whether it has tripped."""
        return self._event.wait(max(seconds, 0.0))

    def trip(self, reason: str) -> None:
        if not self._event.is_set():
            self.reason = reason
            self.tripped_at = time.perf_counter()
            log.error("e-stop: %s", reason)
        self._event.set()

    def __enter__(self) -> EStop:
        if threading.current_thread() is threading.main_thread():
            self._previous_handler = signal.signal(signal.SIGINT, lambda *_: self.trip("Ctrl-C"))
        if self._keys and sys.stdin is not None and sys.stdin.isatty():
            self._start_key_reader()
        return self

    def __exit__(self, *exc: object) -> None:
        self._closing.set()
        if self._reader is not None:
            self._reader.join(timeout=1.0)
        if self._terminal is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._terminal)
        if self._previous_handler is not None:
            signal.signal(signal.SIGINT, self._previous_handler)

    def _start_key_reader(self) -> None:
        import termios
        import tty

        fd = sys.stdin.fileno()
        self._terminal = termios.tcgetattr(fd)
        tty.setcbreak(fd)

        def read_keys() -> None:
            while not self._closing.is_set():
                ready, _, _ = select.select([fd], [], [], 0.05)
                if ready and os.read(fd, 1).decode(errors="ignore") in self.KEYS:
                    self.trip("key pressed")

        self._reader = threading.Thread(target=read_keys, name="lmls-estop-keys", daemon=True)
        self._reader.start()
