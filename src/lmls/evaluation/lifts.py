"""Where traced episodes (`lmls eval --trace`) lifted their object, how deep the grasp was, and whether it held.

A pick-and-place grasp that closes too high on the object holds it by its top edge, and the object slides
out during the carry. From each step's trace (the hand's and the object's positions after the step, metres,
Meta-World's world frame with z up), an episode's lift is the first step whose object stands `rise` above
where it started. The grasp's depth is the hand's height above the object at that step: the smaller, the
lower the fingers closed on it. The object falls at the first step after the lift where the hand is more
than `loose` above it (out of the fingers, on its way down or landed); how far it slid is how much the hand's
height above it grew from the lift to the last step it was still held.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

__all__ = ["lift_of", "summarise_lifts"]


def lift_of(trace: list[dict], rise: float = 0.01, loose: float = 0.08) -> dict | None:
    """The lift of one traced episode: {lift_step, hand_above_object_m, slid_m, fell_at (step or None)}, or
    None when the object never rose `rise` metres above its start height. Steps are the trace's own numbers."""
    if not trace:
        return None
    start = float(trace[0]["object_after"][2])
    lifted = next((k for k, step in enumerate(trace) if float(step["object_after"][2]) > start + rise), None)
    if lifted is None:
        return None

    def above(k: int) -> float:
        return float(trace[k]["hand_after"][2]) - float(trace[k]["object_after"][2])

    fell = next((k for k in range(lifted + 1, len(trace)) if above(k) > loose), None)
    last_up = (fell if fell is not None else len(trace)) - 1
    return {
        "lift_step": trace[lifted]["step"],
        "hand_above_object_m": round(above(lifted), 4),
        "slid_m": round(above(last_up) - above(lifted), 4),
        "fell_at": None if fell is None else trace[fell]["step"],
    }


def summarise_lifts(records: Iterable[dict]) -> dict:
    """Over an evaluation's traced episode records: how many lifted, held (lifted and never fell) and fell,
    the hand's height above the object at the lift and how far it slid, for the held and the fallen (each's
    median, min and max), and how many of each ended solved (success_end)."""
    lifts = [(lift_of(r["trace"]), bool(r["success_end"])) for r in records]
    held = [(lift, solved) for lift, solved in lifts if lift is not None and lift["fell_at"] is None]
    fell = [(lift, solved) for lift, solved in lifts if lift is not None and lift["fell_at"] is not None]

    def spread(group: list, key: str) -> dict | None:
        values = np.array([lift[key] for lift, _ in group])
        if not len(values):
            return None
        return {"median": float(np.median(values)), "min": float(values.min()), "max": float(values.max())}

    return {
        "episodes": len(lifts),
        "lifted": len(held) + len(fell),
        "held": len(held),
        "fell": len(fell),
        "held_solved_end": sum(solved for _, solved in held),
        "fell_solved_end": sum(solved for _, solved in fell),
        "hand_above_object_held_m": spread(held, "hand_above_object_m"),
        "hand_above_object_fell_m": spread(fell, "hand_above_object_m"),
        "slid_held_m": spread(held, "slid_m"),
        "slid_fell_m": spread(fell, "slid_m"),
        "per_episode": [lift for lift, _ in lifts],
    }
