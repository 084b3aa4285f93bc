"""The random-action baseline: a uniformly random candidate action every step.

It draws from the same candidate set as the LMLS planner (actions from the
training data), so the gap between the two is what planning adds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lmls import geometry
from lmls.control.controller import Action, check_images
from lmls.models.checkpoint import load_candidates, load_checkpoint_config, resolve_checkpoint

__all__ = ["RandomController"]


class RandomController:
    """Executes random dataset actions; never closes the gripper, never stops."""

    def __init__(
        self, candidates: np.ndarray, encoding: geometry.ActionEncoding | str, step_size: float, seed: int = 0
    ) -> None:
        self.candidates = np.asarray(candidates, dtype=np.float64)
        self.encoding = geometry.ActionEncoding.parse(encoding)
        self.step_size = step_size
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    @classmethod
    def from_pretrained(cls, path: Path | str, seed: int = 0) -> RandomController:
        """Uses the candidate actions stored with a checkpoint of any method."""
        folder = resolve_checkpoint(Path(path))
        saved = load_checkpoint_config(folder)
        candidates = load_candidates(folder)
        return cls(candidates.numpy(), saved["model"]["encoding"], float(saved["model"]["median_step_m"]), seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng([self.seed, seed])

    def act(self, image: np.ndarray, goal_image: np.ndarray) -> Action:
        check_images(image, goal_image)
        choice = int(self.rng.integers(len(self.candidates)))
        motion = geometry.decode_action(self.candidates[choice], self.encoding, step_size=self.step_size)
        return Action(motion=motion, gripper_close=False, done=False, info={"candidate": choice})
