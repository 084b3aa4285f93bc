"""Trunk features of the images a controller sees, prepared exactly as in training's validation.

Every trained controller (LMLS and the baselines) encodes the current image
each step and the goal image once per goal: the training centre view at the
checkpoint's input size, then the trunk, by default traced and frozen for
inference on a CPU (`inference_trunk`: batch norm folded; the eager trunk where
tracing cannot run), as the training feature cache computes them. The planner's
`encoder` option picks another path (`encoder_path`; int8 calibrates on the
checkpoint's training frames, `checkpoint_calibration`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lmls.data.augment import center_view
from lmls.data.config import AugmentConfig
from lmls.errors import ConfigError
from lmls.models.encoder import Trunk, encoder_path

__all__ = ["ImageFeatures", "checkpoint_calibration", "training_run"]


def _view(model_info: dict) -> AugmentConfig:
    return AugmentConfig(input_size=int(model_info["input_size"]), jitter=0.0, grayscale_p=0.0)


def training_run(saved: dict, purpose: str) -> tuple[dict, Path]:
    """(the run's training settings in today's layout, its dataset folder) of a checkpoint's config.json; a
    ConfigError saying what needs the dataset (`purpose`) where it is not an lmls dataset here."""
    from lmls.models.checkpoint import migrate_config

    train = migrate_config(saved["config"], str(saved.get("method", "lmls")))["run"]
    dataset = Path(train["dataset"])
    if not (dataset / "meta" / "info.json").is_file():
        raise ConfigError(
            f"config.json of the checkpoint: dataset {dataset} (field config.run.dataset) is not an lmls dataset "
            f"here; {purpose}: run from the folder the run was trained in, or restore the dataset at that path"
        )
    return train, dataset


def checkpoint_calibration(saved: dict, encoder: str) -> torch.Tensor | None:
    """For --encoder int8, the images its trunk calibrates on: `calibration_images` of the checkpoint's training
    dataset, at the controller's view; None for every other path."""
    if encoder != "int8":
        return None
    from lmls.data.dataset import EpisodeDataset
    from lmls.data.trunk_features import calibration_images

    train, dataset = training_run(saved, "--encoder int8 calibrates on the run's training frames")
    with EpisodeDataset(dataset, stride=int(train["stride"]), progress=False) as ds:
        return calibration_images(ds, _view(saved["model"]))


class ImageFeatures:
    """features(image) -> (1, F) trunk features (`batch` for several); goal(image) the same, computed once per
    distinct goal."""

    def __init__(
        self,
        trunk: Trunk,
        model_info: dict,
        device: torch.device,
        path: str = "traced",
        calibration: torch.Tensor | None = None,
    ) -> None:
        self.view = _view(model_info)
        self.device = device
        trunk = trunk.eval()
        self.trunk = encoder_path(trunk, self.view.input_size, device, path, calibration)
        self._goal_key: bytes | None = None
        self._goal: torch.Tensor | None = None

    @torch.no_grad()
    def __call__(self, image: np.ndarray) -> torch.Tensor:
        return self.batch(image[None])

    @torch.no_grad()
    def batch(self, images: np.ndarray) -> torch.Tensor:
        """(B, F) trunk features of a batch of images (B, H, W, 3)."""
        x = center_view(torch.from_numpy(np.ascontiguousarray(images)), self.view).to(self.device)
        return self.trunk(x)

    def goal(self, goal_image: np.ndarray) -> torch.Tensor:
        key = goal_image.tobytes()
        if key != self._goal_key:
            self._goal, self._goal_key = self(goal_image), key
        assert self._goal is not None
        return self._goal

    def reset(self) -> None:
        self._goal_key = self._goal = None
