"""`lmls eval --agreement`: how far the controller's choices are from the task's scripted expert's, by phase.

At every state the controller visits, the expert is asked what it would do there. A step records the angle
between the world-frame translation of the chosen motion and the expert's (degrees; none where either barely
moves), whether the controller's gripper decision matches the expert's, and the task's phase at that state,
read from Meta-World's flags:

- approach: the hand is not yet near the object (near_object 0);
- grasp: near it, not holding it (grasp_success 0);
- carry or turn: holding or working it (grasp_success 1), the task not yet solved;
- solved: the task is solved at this state (what follows is hold, release or undo).

A task whose flags do not say its phase reads it off its state instead (`SimTaskSpec.phase`): dial-turn,
which holds nothing, is in the approach until the hand is where its expert starts to push the dial round, and
turning it from there; it has no grasp phase.

The first step of an episode, whose state comes from a reset that reports no flags, is "start"; tasks
without those flags (the simulated Panda's knob) put every other step in one phase, "all". The evaluation's
`agreement` aggregates the steps of every episode per phase; a low angle with failed episodes says the
motion is right and something else (the gripper, the stop) is not, and the reverse names the planner.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PHASES", "StepAgreement", "phase_of", "step_agreement", "summarise"]

PHASES = ("start", "approach", "grasp", "carry or turn", "solved", "all")

_STILL_M = 1e-4
"""A translation shorter than this (metres, or expert units times the action scale) has no direction."""

StepAgreement = tuple[str, float | None, bool | None]
"""(phase, angle in degrees or None, gripper decisions equal or None)."""


def phase_of(info: dict, solved: bool, state_phase: str | None = None) -> str:
    """The task's phase at a state with Meta-World's `info` flags; `state_phase`: the phase the task reads off
    the state itself, where its flags do not say it (`SimTaskSpec.phase`)."""
    if solved:
        return "solved"
    if not info:
        return "start"
    if state_phase is not None:
        return state_phase
    if "near_object" not in info or "grasp_success" not in info:
        return "all"
    if not info["near_object"] and not info["grasp_success"]:
        return "approach"
    return "carry or turn" if info["grasp_success"] else "grasp"


def step_agreement(
    camera_pose: np.ndarray,
    motion: np.ndarray,
    gripper_close: bool | None,
    expert_command: np.ndarray,
    expert_scale: float,
    phase: str,
) -> StepAgreement:
    """One step's agreement: the chosen camera-frame `motion` (4, 4) taken to the world by the camera's pose,
    against the expert's command (its first three entries a world-frame translation of `expert_scale` metres
    per unit, its fourth > 0 to close the gripper)."""
    chosen = camera_pose[:3, :3] @ motion[:3, 3]
    expert = np.asarray(expert_command[:3], dtype=np.float64) * expert_scale
    angle = None
    if np.linalg.norm(chosen) > _STILL_M and np.linalg.norm(expert) > _STILL_M:
        cosine = float(chosen @ expert / (np.linalg.norm(chosen) * np.linalg.norm(expert)))
        angle = round(float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))), 2)
    gripper = None if gripper_close is None else bool(gripper_close) == bool(expert_command[3] > 0)
    return phase, angle, gripper


def summarise(episodes: list[list[StepAgreement]]) -> dict[str, dict[str, float | int | None]]:
    """Per phase: steps, steps with an angle, the angle's mean and median, the share of steps within 45
    degrees, and the share of steps whose gripper decision matched the expert's."""
    out: dict[str, dict[str, float | int | None]] = {}
    steps = [s for episode in episodes for s in episode]
    for phase in PHASES:
        mine = [s for s in steps if s[0] == phase]
        if not mine:
            continue
        angles = np.array([a for _, a, _ in mine if a is not None], dtype=np.float64)
        grips = [g for _, _, g in mine if g is not None]
        out[phase] = {
            "steps": len(mine),
            "steps_with_angle": int(angles.size),
            "mean_angle_deg": float(angles.mean()) if angles.size else None,
            "median_angle_deg": float(np.median(angles)) if angles.size else None,
            "within_45_deg": float((angles <= 45.0).mean()) if angles.size else None,
            "gripper_agreement": float(np.mean(grips)) if grips else None,
        }
    return out
