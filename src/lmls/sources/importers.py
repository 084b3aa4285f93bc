"""`lmls import <format>`: demonstrations from disk into an lmls dataset.

Formats (one registry, so the CLI lists exactly what exists):
  official  the authors' released recordings: per-frame pickles + a gripper CSV
  frames    a folder of image frames + a CSV of timestamped poses (T265, phone VIO)
  lerobot   an existing LeRobot v3 dataset with a camera and pose columns
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from lmls.registry import Registry
from lmls.sources import import_frames, import_lerobot, import_official

__all__ = ["IMPORTERS", "Importer"]


@dataclass(frozen=True)
class Importer:
    """An import format: its config type, its run function and a one-line summary."""

    config: type
    run: Callable[[Any], None]
    summary: str


IMPORTERS: Registry[Importer] = Registry("import format")
for _module in (import_official, import_frames, import_lerobot):
    IMPORTERS.add(_module.NAME, Importer(_module.CONFIG, _module.run, _module.SUMMARY))
