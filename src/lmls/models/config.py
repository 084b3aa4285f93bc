"""What the image encoder is made of and where its trunk's weights come from (torch-free, for the CLI).

`lmls.models.encoder` builds the networks these describe; `lmls.models.weights`
reads the weight files.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

from lmls.errors import ConfigError, UnknownNameError

__all__ = ["ENCODER_PATHS", "EncoderConfig", "EncoderPath", "TrunkWeights"]

EncoderPath = Literal["traced", "eager", "channels-last", "compile", "bf16", "int8"]
"""How the trunk runs for inference (`lmls.models.encoder.encoder_path`); eager fp32 is the reference."""
ENCODER_PATHS: tuple[str, ...] = get_args(EncoderPath)


class TrunkWeights(str, enum.Enum):
    """Where the ResNet-18 trunk's weights come from."""

    RANDOM = "random"
    """Random initialisation (a weak representation: the paper's ablations need a pre-trained one)."""
    R3M = "r3m"
    """R3M's model.pt (the paper's choice)."""
    TORCHVISION = "torchvision"
    """An ImageNet ResNet-18 state dict from torchvision (the paper's weaker ablation)."""
    LMLS = "lmls"
    """A trunk pre-trained by `lmls pretrain` (its trunk.safetensors)."""

    @classmethod
    def parse(cls, value: str | TrunkWeights) -> TrunkWeights:
        try:
            return cls(value)
        except ValueError:
            raise UnknownNameError("trunk weights", str(value), [w.value for w in cls]) from None


@dataclass
class EncoderConfig:
    """The image encoder."""

    # Architecture
    embedding_dim: int = 128
    """Size of the L2-normalised embedding i (paper: 128)."""
    standardize_features: bool = True
    """Z-score trunk features with dataset statistics before the head (needed for frozen trunks)."""
    std_floor: float = 0.01
    """Floor of each feature's std when z-scoring, as a fraction of the mean std (0: only 1e-6)."""
    pool_grid: int = 1
    """Trunk output pooling: 1 is the global average (paper, 512-d); k keeps a k x k grid (512 k^2-d)."""
    # Weights
    weights: TrunkWeights = TrunkWeights.RANDOM
    """Trunk initialisation: random, r3m (model.pt), torchvision (ImageNet state dict) or lmls (pretrain)."""
    weights_path: Path | None = None
    """Local file with the trunk weights (required unless weights is random)."""

    def __post_init__(self) -> None:
        self.weights = TrunkWeights.parse(self.weights)
        if self.embedding_dim < 1:
            raise ConfigError(f"embedding_dim must be >= 1, got {self.embedding_dim}")
        if self.std_floor < 0:
            raise ConfigError(f"std_floor must be >= 0, got {self.std_floor}")
        if not 1 <= self.pool_grid <= 8:
            raise ConfigError(f"pool_grid must be in [1, 8], got {self.pool_grid}")
        if self.weights is TrunkWeights.RANDOM and self.weights_path is not None:
            raise ConfigError(
                f"weights_path {self.weights_path} given with weights 'random'; pass the kind "
                "of file with --weights r3m|torchvision|lmls"
            )
        if self.weights is not TrunkWeights.RANDOM and self.weights_path is None:
            raise ConfigError(f"weights '{self.weights.value}' needs --weights-path to the local file")
