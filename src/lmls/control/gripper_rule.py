"""How a controller decides the gripper: G against its threshold, or the one state the demonstrations held.

A run whose labelled training frames all carry one label (a door opened or a dial turned with the gripper
closed throughout) gives G nothing to separate. Trained on one class, a classifier learns the prior only as
far as its steps take it; near 0.5 its decision flips from image to image, and on a wrist camera each flip
changes the image the next decision sees. Such a run's checkpoint records the label as `gripper_constant`
(`lmls.data.transitions.constant_label`), and its controllers hold that state instead of asking G.
Checkpoints written before lmls recorded it keep G's decision.

Where G decides, `GripperPatience` may hold the gripper's state until G has decided the other one at several
steps in a row (`PlannerConfig.gripper_patience`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

__all__ = ["GripperPatience", "GripperRule"]


@dataclass(frozen=True)
class GripperRule:
    """A checkpoint's gripper decision: none (no labelled frames), a constant, or G's probability."""

    trained: bool = True
    """Whether the run had gripper-labelled frames (False: the controller leaves the gripper to its caller)."""
    constant: bool | None = None
    """The state every labelled training frame had (True closed), held throughout; None: G decides."""

    @classmethod
    def of(cls, saved: dict) -> GripperRule:
        """The rule of a checkpoint's saved config."""
        constant = saved.get("gripper_constant")
        return cls(bool(saved.get("gripper_trained", True)), None if constant is None else bool(constant))

    def decide(
        self,
        logits: Callable[[], torch.Tensor],
        threshold: float,
        info: dict,
        patience: GripperPatience | None = None,
    ) -> bool | None:
        """Close (True), open (False) or None; `logits()` gives G's (1,) logit and is called only when G decides.
        Records G's probability (1 or 0 for a constant) in `info` as `gripper_probability`. With `patience`, G's
        decision passes through it (a constant does not)."""
        if not self.trained:
            return None
        if self.constant is not None:
            info["gripper_probability"] = float(self.constant)
            return self.constant
        with torch.no_grad():
            probability = float(torch.sigmoid(logits())[0])
        info["gripper_probability"] = probability
        wanted = probability > threshold
        return wanted if patience is None else patience.update(wanted)


@dataclass
class GripperPatience:
    """An episode's gripper state, changed only once G has decided the other state at `steps` steps in a row."""

    steps: int = 1
    """Decisions in a row that change the state (1: every decision is obeyed at once)."""
    closed: bool = False
    """The state commanded now: open after a reset (the simulator starts open; on an arm the first command,
    open, is sent as the loop starts)."""
    pending: int = 0
    """How many of the latest decisions in a row wanted the other state."""

    def reset(self) -> None:
        """A new episode: open, nothing pending."""
        self.closed, self.pending = False, 0

    def update(self, wanted: bool) -> bool:
        """The state to command after G decided `wanted`."""
        self.pending = 0 if wanted == self.closed else self.pending + 1
        if self.pending >= self.steps:
            self.closed, self.pending = wanted, 0
        return self.closed
