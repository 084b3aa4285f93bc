"""Human-like demonstrations from any scripted expert: `lmls collect --demonstrators mixed`.

The scripted experts move at one speed, never pause and take the same path from the
same start: BC's best case. The paper's demonstrations are people with a grabber stick,
each with a style and pace of their own, who stop to grasp, hesitate, tremble and
correct themselves. `HumanLike` turns a scripted expert's commands into such a
person's, one episode at a time: each episode draws a style (`STYLES`: brisk, careful or
loose, with its parameters drawn within the style's ranges), and every command is then

    xyz = speed(t) * expert_xyz + tremor(t)    (a pause: a still hand's tremor; a hesitation: -0.3 * expert_xyz)

with the gripper command the expert's (a rotation command, as the knob's wrist yaw, is paced,
paused and hesitated like the motion). The speed varies slowly around the style's pace,
the tremor is correlated noise (the hand drifts rather than jitters) that grows with the
commanded motion, as human motor noise does (a hand slowing onto a target steadies; a still
one trembles at TREMOR_STILL of its moving size), pauses start at
random and, for some styles, whenever the gripper command changes (stopping to grasp),
and a hesitation backs off for a step or two. Meta-World tasks also vary the approach:
the expert aims up to the style's radius beside the object, then recovers onto it
(`lmls.envs.approach_offset`). The expert is a feedback controller, so it corrects what
the person's hand did at the next step, and the camera poses (so the dataset's actions)
record the motion that was executed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from lmls.errors import ConfigError

__all__ = [
    "HESITATION_GAIN",
    "STYLES",
    "TREMOR_CORRELATION",
    "TREMOR_STILL",
    "DemoStyle",
    "Demonstrators",
    "HumanLike",
    "StyleRanges",
    "check_demonstrations",
]

Demonstrators = Literal["expert", "mixed"]
"""Who demonstrates (`lmls collect --demonstrators`, `lmls bench --demonstrators`): the task's scripted experts
as they are, or human-like demonstrators over them."""


def check_demonstrations(approach_offset_cm: float, demonstrators: str) -> None:
    """Refuses an approach offset outside [0, 10] cm, and one given with mixed demonstrators (each of whom draws
    their own), as lmls collect and lmls bench take them."""
    if not 0.0 <= approach_offset_cm <= 10.0:
        raise ConfigError(f"approach_offset must be in [0, 10] cm, got {approach_offset_cm}")
    if demonstrators == "mixed" and approach_offset_cm > 0:
        raise ConfigError(
            "demonstrators mixed draws each episode's approach offset from its style; leave approach_offset at 0"
        )


HESITATION_GAIN = -0.3
"""A hesitation's command, a fraction of the expert's (negative: the hand backs off)."""


@dataclass(frozen=True)
class StyleRanges:
    """The ranges one style's episodes draw their parameters from (uniform; pairs are (low, high))."""

    speed: tuple[float, float]
    """Mean pace, a fraction of the expert's command."""
    sway: tuple[float, float]
    """Amplitude of the pace's slow variation, a fraction of the pace."""
    period: tuple[float, float]
    """Period of that variation, steps."""
    pause_rate: tuple[float, float]
    """Probability per step of starting a pause."""
    pause_steps: tuple[int, int]
    """Length of a pause, steps (inclusive)."""
    grasp_pause: float
    """Probability of pausing when the gripper command changes."""
    hesitation_rate: tuple[float, float]
    """Probability per step of starting a hesitation (1-2 steps backing off)."""
    tremor: tuple[float, float]
    """Std of the hand's tremor while it moves at the expert's full command, cm a step."""
    approach_cm: tuple[float, float]
    """Radius the approach may aim beside the object, cm (Meta-World tasks)."""


STYLES: dict[str, StyleRanges] = {
    "brisk": StyleRanges(
        speed=(0.8, 1.0),
        sway=(0.0, 0.15),
        period=(20.0, 60.0),
        pause_rate=(0.0, 0.01),
        pause_steps=(1, 3),
        grasp_pause=0.2,
        hesitation_rate=(0.0, 0.01),
        tremor=(0.0, 0.1),
        approach_cm=(0.0, 1.0),
    ),
    "careful": StyleRanges(
        speed=(0.45, 0.7),
        sway=(0.1, 0.3),
        period=(15.0, 40.0),
        pause_rate=(0.01, 0.04),
        pause_steps=(2, 6),
        grasp_pause=0.9,
        hesitation_rate=(0.01, 0.03),
        tremor=(0.0, 0.1),
        approach_cm=(0.0, 0.5),
    ),
    "loose": StyleRanges(
        speed=(0.65, 0.9),
        sway=(0.1, 0.3),
        period=(15.0, 40.0),
        pause_rate=(0.0, 0.02),
        pause_steps=(1, 4),
        grasp_pause=0.5,
        hesitation_rate=(0.0, 0.02),
        tremor=(0.15, 0.35),
        approach_cm=(1.0, 2.5),
    ),
}
"""The styles an episode's demonstrator is drawn from, each equally likely."""


@dataclass(frozen=True)
class DemoStyle:
    """One episode's demonstrator: a style and the parameters drawn within its ranges."""

    style: str
    speed: float
    sway: float
    period: float
    phase: float
    pause_rate: float
    pause_steps: tuple[int, int]
    grasp_pause: float
    hesitation_rate: float
    tremor: float
    approach_cm: float

    @classmethod
    def draw(cls, rng: np.random.Generator, approach: bool = True) -> DemoStyle:
        """A style drawn from STYLES (equally likely), its parameters uniform within the style's ranges;
        `approach=False` (tasks without an object to aim beside, e.g. the knob): no approach offset."""
        name = list(STYLES)[int(rng.integers(len(STYLES)))]
        ranges = STYLES[name]

        def uniform(bounds: tuple[float, float]) -> float:
            return round(float(rng.uniform(*bounds)), 4)

        return cls(
            style=name,
            speed=uniform(ranges.speed),
            sway=uniform(ranges.sway),
            period=uniform(ranges.period),
            phase=uniform((0.0, 2 * np.pi)),
            pause_rate=uniform(ranges.pause_rate),
            pause_steps=ranges.pause_steps,
            grasp_pause=ranges.grasp_pause,
            hesitation_rate=uniform(ranges.hesitation_rate),
            tremor=uniform(ranges.tremor),
            approach_cm=uniform(ranges.approach_cm) if approach else 0.0,
        )

    def record(self) -> dict:
        """The style as stored with the episode (`info["demonstrator"]`)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


TREMOR_CORRELATION = 0.8
"""The tremor's correlation from one step to the next (an AR(1) process: the hand drifts)."""
TREMOR_STILL = 0.1
"""A still hand's tremor, a fraction of its tremor at the expert's full command (a norm of 1 or more)."""


class HumanLike:
    """One episode of a person demonstrating with the expert's intent: `command` turns each of the expert's
    commands into the one the person's hand executes."""

    def __init__(self, style: DemoStyle, rng: np.random.Generator, unit_m: float = 0.01) -> None:
        """`unit_m`: metres of hand motion per unit of the expert's xyz command (Meta-World's 1 cm; the
        task's `expert_unit_m`), which turns the style's tremor into command units."""
        self.style, self.rng = style, rng
        self.tremor_units = style.tremor / 100.0 / unit_m
        self.step = 0
        self.pauses = self.hesitations = 0
        """Pauses and hesitations started so far."""
        self._pause_left = self._hesitate_left = 0
        self._tremor = np.zeros(3)
        self._last_grip: float | None = None

    def speed(self, step: int) -> float:
        """The pace at `step`, a fraction of the expert's command."""
        s = self.style
        return s.speed * (1.0 + s.sway * np.sin(2 * np.pi * step / s.period + s.phase))

    def command(self, expert_command: np.ndarray) -> np.ndarray:
        """The executed command for the expert's ([dx, dy, dz, grip], then any rotation): paced, trembling,
        paused or hesitating; the gripper command (entry 3) is the expert's. Clipped to [-1, 1]."""
        s, rng = self.style, self.rng
        expert = np.asarray(expert_command, dtype=np.float64)
        grip = float(expert[3])
        rho = TREMOR_CORRELATION
        self._tremor = rho * self._tremor + np.sqrt(1 - rho**2) * self.tremor_units * rng.normal(size=3)
        moving = min(1.0, float(np.linalg.norm(expert[:3])))
        if self._pause_left == 0 and self._hesitate_left == 0:
            gripper_changed = self._last_grip is not None and grip != self._last_grip
            if (gripper_changed and rng.uniform() < s.grasp_pause) or rng.uniform() < s.pause_rate:
                self._pause_left = int(rng.integers(s.pause_steps[0], s.pause_steps[1] + 1))
                self.pauses += 1
            elif rng.uniform() < s.hesitation_rate:
                self._hesitate_left = int(rng.integers(1, 3))
                self.hesitations += 1
        self._last_grip = grip
        executed = expert.copy()
        motion = np.r_[0:3, 4 : len(expert)]  # every entry but the gripper's (e.g. the knob's wrist yaw)
        if self._pause_left > 0:
            self._pause_left -= 1
            executed[motion] = 0.0
            executed[:3] += TREMOR_STILL * self._tremor
        elif self._hesitate_left > 0:
            self._hesitate_left -= 1
            executed[motion] = HESITATION_GAIN * expert[motion]
        else:
            executed[motion] = self.speed(self.step) * expert[motion]
            executed[:3] += (TREMOR_STILL + (1 - TREMOR_STILL) * moving) * self._tremor
        self.step += 1
        return np.clip(executed, -1.0, 1.0).astype(np.asarray(expert_command).dtype)

    def summary(self) -> dict:
        """The style and what this episode did with it (stored with the episode)."""
        return self.style.record() | {"pauses_taken": self.pauses, "hesitations_taken": self.hesitations}
