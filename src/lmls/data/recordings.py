"""Files of recorded demonstrations that several readers share: folders of frames in natural order, and the
gripper CSV of the authors' recordings (the frame where the gripper closes, and where it opens again)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lmls.data.episode import GRIPPER_UNLABELLED
from lmls.errors import SourceError

__all__ = ["natural_key", "read_gripper_csv"]


def natural_key(path: Path) -> list[object]:
    """Sort key that orders frame2 before frame10 (numbers compared as numbers)."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


def read_gripper_csv(folder: Path, length: int) -> np.ndarray:
    """Per-frame labels from the folder's CSV: closed from the first number on (open again
    from the second, if given); all unlabelled when there is no CSV."""
    files = sorted(folder.glob("*.csv"))
    labels = np.full(length, GRIPPER_UNLABELLED, np.int64)
    if not files:
        return labels
    numbers = [int(n) for n in re.findall(r"-?\d+", files[0].read_text())]
    if not numbers:
        raise SourceError(f"{files[0]}: expected the frame index where the gripper closes, found no number")
    close = numbers[0]
    reopen = numbers[1] if len(numbers) > 1 else length
    if not 0 <= close <= length or reopen < close:
        raise SourceError(f"{files[0]}: gripper close frame {close} is outside the demonstration's {length} frames")
    labels[:] = 0
    labels[close:reopen] = 1
    return labels
