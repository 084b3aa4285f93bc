"""The LMLS objective (paper, Sec. 3 and Algorithm 1).

    L = lambda_d * L_d + lambda_F * L_F
    L_F = MSE(F(i_t, a_t), i_{t+1})
    L_d = CrossEntropy([cos(F(i_t, a_t), i_g), cos(F(i_t, a_1), i_g), ..., cos(F(i_t, a_M), i_g)] / tau, 0)

All embeddings are unit vectors, so cos is a dot product. tau = 1 gives the raw
cosines of the paper and the authors' code; the `cpu` preset uses tau = 0.1
(docs/LEARNING.md). In pool mode the logits run over a fixed action
pool and the label is the pool member nearest the true action.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from lmls.models.dynamics import Dynamics
from lmls.training.config import LossConfig

__all__ = ["lmls_loss"]


def _chunk_scores(dynamics: Dynamics, z_t: torch.Tensor, actions: torch.Tensor, z_goal: torch.Tensor) -> torch.Tensor:
    """cos(F(i_t, a), i_g) for candidate actions (N, |a|) or (B, N, |a|): (B, N)."""
    return torch.einsum("bnd,bd->bn", dynamics.forward_candidates(z_t, dynamics.action_features(actions)), z_goal)


def _scores(
    dynamics: Dynamics, z_t: torch.Tensor, actions: torch.Tensor, z_goal: torch.Tensor, chunk: int | None
) -> torch.Tensor:
    """`_chunk_scores` of all candidates, `chunk` at a time with activation checkpointing when given
    (the action features too are made per chunk, so nothing of size B x M x hidden is held)."""
    count = actions.shape[-2]
    if chunk is None or chunk >= count:
        return _chunk_scores(dynamics, z_t, actions, z_goal)
    from torch.utils.checkpoint import checkpoint

    parts = [
        checkpoint(_chunk_scores, dynamics, z_t, actions[..., start : start + chunk, :], z_goal, use_reentrant=False)
        for start in range(0, count, chunk)
    ]
    return torch.cat(parts, dim=1)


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
    negatives (B, M, |a|), or (M, |a|) shared by the batch (dataset mode), or
    pool (P, |a|) with pool_labels (B,) (pool mode).
    """
    if (negatives is None) == (pool is None):
        raise ValueError("pass either negatives (dataset mode) or pool + pool_labels (pool mode)")
    positive = dynamics(z_t, actions)  # (B, D)
    if negatives is not None:
        scores = _scores(dynamics, z_t, negatives, z_goal, config.chunk)  # (B, M)
        logits = torch.cat([(positive * z_goal).sum(-1, keepdim=True), scores], dim=1)  # (B, 1+M)
        labels = torch.zeros(len(z_t), dtype=torch.long, device=z_t.device)
    else:
        assert pool_labels is not None
        logits = _scores(dynamics, z_t, pool, z_goal, config.chunk)  # (B, P)
        labels = pool_labels
    logits = logits / config.temperature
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
