"""`lmls import <format>`: demonstrations from disk into an lmls dataset.

Formats (one registry, so the CLI lists exactly what exists):
  official  the authors' released recordings: per-frame pickles + a gripper CSV
  frames    a folder of image frames + a CSV of timestamped poses (T265, phone VIO)
  lerobot   an existing LeRobot v3 dataset with a camera and pose columns
  umi       a Universal Manipulation Interface replay buffer (zarr, JPEG-XL frames, SLAM tip poses)

Each entry names its module, which is imported only when the format is used.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from lmls.registry import Registry

__all__ = ["IMPORTERS", "Importer"]


@dataclass(frozen=True)
class Importer:
    """An import format: the module that reads it (its CONFIG and run) and a one-line summary."""

    module: str
    summary: str

    @property
    def config(self) -> type:
        """The format's config dataclass."""
        return importlib.import_module(self.module).CONFIG

    @property
    def run(self) -> Callable[[Any], None]:
        """Imports a dataset as the config says."""
        return importlib.import_module(self.module).run


IMPORTERS: Registry[Importer] = Registry("import format")
IMPORTERS.add(
    "official",
    Importer(
        "lmls.sources.import_official",
        "the authors' released recordings: per-frame pickles + a gripper CSV (needs --trust-pickle)",
    ),
)
IMPORTERS.add(
    "frames",
    Importer("lmls.sources.import_frames", "folders of image frames + a CSV of timestamped poses (T265, phone VIO)"),
)
IMPORTERS.add(
    "lerobot",
    Importer("lmls.sources.import_lerobot", "an existing LeRobot v3 dataset, naming its camera and pose columns"),
)
IMPORTERS.add(
    "umi",
    Importer(
        "lmls.sources.import_umi",
        "a UMI replay buffer (DATASET.zarr.zip or a zarr folder): a wrist camera with SLAM poses and gripper widths",
    ),
)
