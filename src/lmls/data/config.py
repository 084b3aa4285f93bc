"""How training tuples and network inputs are drawn from a dataset, torch-free (the CLI's help needs them)."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from lmls.errors import ConfigError

__all__ = ["AugmentConfig", "GoalMode"]


class GoalMode(str, enum.Enum):
    LAST = "last"
    """The episode's last frame (the paper)."""
    LATER = "later"
    """A random later frame of the same episode (the authors' code)."""
    LATER_CLOSED = "later-closed"
    """A random later frame of the same episode with the gripper labelled closed (on pick-place, the carry);
    the episode's last frame where no later frame is."""


@dataclass
class AugmentConfig:
    """Image sizes and augmentations (paper defaults)."""

    input_size: int = 224
    """Side of the square network input, pixels (paper: 224)."""
    jitter: float = 0.2
    """Colour jitter strength: brightness, contrast and saturation factors in [1 - j, 1 + j] (paper: 0.2)."""
    grayscale_p: float = 0.05
    """Probability of converting an image to grayscale (paper: 0.05)."""
    crop: bool = True
    """Random crop from the slightly larger resize (paper: 224 from 240); centre crop when False."""

    def __post_init__(self) -> None:
        if not 16 <= self.input_size <= 512:
            raise ConfigError(f"input_size must be in [16, 512] pixels, got {self.input_size}")
        if not 0 <= self.jitter < 1 or not 0 <= self.grayscale_p <= 1:
            raise ConfigError(
                f"jitter must be in [0, 1) and grayscale_p in [0, 1], got {self.jitter} and {self.grayscale_p}"
            )

    @property
    def resize_size(self) -> int:
        """Side of the resize the crop is taken from, pixels (240 for the paper's 224)."""
        return round(self.input_size * 240 / 224)
