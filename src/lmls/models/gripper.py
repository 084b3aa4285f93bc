"""The gripper classifier G: p(close | image), one linear layer on trunk features.

The paper trains it with BCE on fewer than 100 labelled frames; the gripper is
handled by G rather than as part of the action.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["GripperClassifier"]


class GripperClassifier(nn.Module):
    """G(features) -> logit of closing the gripper (one linear layer on trunk features)."""

    def __init__(self, in_dim: int = 512) -> None:
        super().__init__()
        self.linear = nn.Linear(in_dim, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, F) trunk features -> (B,) logits."""
        return self.linear(features).squeeze(-1)
