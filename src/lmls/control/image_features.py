"""Trunk features of the images a controller sees, prepared exactly as in training's validation.

Every trained controller (LMLS and the baselines) encodes the current image
each step and the goal image once per goal: the training centre view at the
checkpoint's input size, then the trunk, by default traced and frozen for
inference on a CPU (`inference_trunk`: batch norm folded; the eager trunk where
tracing cannot run), as the training feature cache computes them. The planner's
`encoder` option picks another path (`encoder_path`).
"""

from __future__ import annotations

import numpy as np
import torch

from lmls.data.augment import center_view
from lmls.data.config import AugmentConfig
from lmls.models.encoder import Trunk, encoder_path

__all__ = ["ImageFeatures"]


class ImageFeatures:
    """features(image) -> (1, F) trunk features; goal(image) the same, computed once per distinct goal."""

    def __init__(self, trunk: Trunk, model_info: dict, device: torch.device, path: str = "traced") -> None:
        self.view = AugmentConfig(input_size=int(model_info["input_size"]), jitter=0.0, grayscale_p=0.0)
        self.device = device
        trunk = trunk.eval()
        self.trunk = encoder_path(trunk, self.view.input_size, device, path)
        self._goal_key: bytes | None = None
        self._goal: torch.Tensor | None = None

    @torch.no_grad()
    def __call__(self, image: np.ndarray) -> torch.Tensor:
        x = center_view(torch.from_numpy(image)[None], self.view).to(self.device)
        return self.trunk(x)

    def goal(self, goal_image: np.ndarray) -> torch.Tensor:
        key = goal_image.tobytes()
        if key != self._goal_key:
            self._goal, self._goal_key = self(goal_image), key
        assert self._goal is not None
        return self._goal

    def reset(self) -> None:
        self._goal_key = self._goal = None
