"""The LMLS model: encoder R, dynamics F and gripper classifier G together.

A pure container: `embed` maps images to unit embeddings, `dynamics` predicts
the next embedding, `gripper` reads trunk features. Training, planning and
checkpoints all hold one of these.
"""

from __future__ import annotations

import torch
from torch import nn

from lmls.models.dynamics import Dynamics
from lmls.models.encoder import Encoder, ProjectionHead, Trunk
from lmls.models.gripper import GripperClassifier

__all__ = ["LMLSModel"]


class LMLSModel(nn.Module):
    """R (trunk + head), F and G."""

    def __init__(self, trunk: Trunk, embedding_dim: int, action_dim: int, standardize_features: bool = True) -> None:
        super().__init__()
        self.encoder = Encoder(trunk, ProjectionHead(embedding_dim, trunk.feature_dim, standardize_features))
        self.dynamics = Dynamics(embedding_dim, action_dim)
        self.gripper = GripperClassifier(trunk.feature_dim)

    @property
    def trunk(self) -> Trunk:
        return self.encoder.trunk

    @property
    def head(self) -> ProjectionHead:
        return self.encoder.head

    def gripper_logits(self, features: torch.Tensor) -> torch.Tensor:
        """(B, F) trunk features -> (B,) logits of closing, on the head's standardised features."""
        if self.head.standardize:
            features = (features - self.head.feature_mean) / self.head.feature_std
        return self.gripper(features)

    def embed(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, S, S) in [0, 1] -> (unit embeddings (B, D), trunk features (B, F))."""
        features = self.trunk(images)
        return self.head(features), features
