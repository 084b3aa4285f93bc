"""The LMLS objective (paper, Sec. 3 and Algorithm 1).

    L = lambda_d * L_d + lambda_F * L_F
    L_F = MSE(F(i_t, a_t), i_{t+1})
    L_d = CrossEntropy([cos(F(i_t, a_t), i_g), cos(F(i_t, a_1), i_g), ..., cos(F(i_t, a_M), i_g)] / tau, 0)

All embeddings are unit vectors, so cos is a dot product. tau = 1 gives the raw
cosines of the paper and the authors' code; the prototype in DESIGN.md needed
tau = 0.1 for InfoNCE to learn. In pool mode the logits run over a fixed action
pool and the label is the pool member nearest the true action.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from lmls.errors import ConfigError
from lmls.models.dynamics import Dynamics

__all__ = ["LossConfig", "lmls_loss"]


@dataclass
class LossConfig:
    """Weights and temperature of the LMLS loss."""

    distance_weight: float = 1.0
    """lambda_d, weight of the InfoNCE distance loss (paper: 1)."""
    dynamics_weight: float = 1.0
    """lambda_F, weight of the dynamics MSE (paper: 1; 0 is the no-dynamics ablation's training)."""
    temperature: float = 1.0
    """tau dividing the cosine logits (1: raw cosines, as the paper and the authors' code)."""

    def __post_init__(self) -> None:
        if self.temperature <= 0:
            raise ConfigError(f"temperature must be > 0, got {self.temperature}")
        if self.distance_weight < 0 or self.dynamics_weight < 0:
            raise ConfigError("distance_weight and dynamics_weight must be >= 0")


def lmls_loss(
    dynamics: Dynamics,
    z_t: torch.Tensor,
    actions: torch.Tensor,
    z_next: torch.Tensor,
    z_goal: torch.Tensor,
    config: LossConfig,
    negatives: torch.Tensor | None = None,
    pool: torch.Tensor | None = None,
    pool_labels: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The LMLS loss of one batch and its parts as floats.

    z_t, z_next, z_goal: (B, D) unit embeddings; actions: (B, |a|). Either
    negatives (B, M, |a|) (dataset mode) or pool (P, |a|) with pool_labels (B,).
    """
    if (negatives is None) == (pool is None):
        raise ValueError("pass either negatives (dataset mode) or pool + pool_labels (pool mode)")
    if negatives is not None:
        candidates = torch.cat([actions[:, None, :], negatives], dim=1)  # (B, 1+M, |a|)
        predicted = dynamics.forward_candidates(z_t, dynamics.action_features(candidates))  # (B, 1+M, D)
        labels = torch.zeros(len(z_t), dtype=torch.long, device=z_t.device)
        positive = predicted[:, 0]
    else:
        assert pool_labels is not None
        predicted = dynamics.forward_candidates(z_t, dynamics.action_features(pool))  # (B, P, D)
        labels = pool_labels
        positive = dynamics(z_t, actions)
    logits = torch.einsum("bmd,bd->bm", predicted, z_goal) / config.temperature  # (B, 1+M) or (B, P)
    loss_distance = F.cross_entropy(logits, labels)
    loss_dynamics = F.mse_loss(positive, z_next)
    loss = config.distance_weight * loss_distance + config.dynamics_weight * loss_dynamics
    with torch.no_grad():
        top1 = (logits.argmax(dim=1) == labels).float().mean()
    return loss, {
        "loss": loss.item(),
        "loss_distance": loss_distance.item(),
        "loss_dynamics": loss_dynamics.item(),
        "top1": top1.item(),
    }
