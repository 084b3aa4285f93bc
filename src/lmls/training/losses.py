"""The LMLS objective (paper, Sec. 3 and Algorithm 1).

    L = lambda_d * L_d + lambda_F * L_F
    L_F = MSE(F(i_t, a_t), i_{t+1})
    L_d = CrossEntropy([cos(F(i_t, a_t), i_g), cos(F(i_t, a_1), i_g), ..., cos(F(i_t, a_M), i_g)] / tau, 0)

With view negatives (`SamplerConfig.view_negatives`), real frames' embeddings v_1 .. v_V join the
candidates as negative states: cos(v_k, i_g) / tau are logits after the positive's.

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
from lmls.training.info_nce import info_nce

__all__ = ["lmls_loss"]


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
    views: torch.Tensor | None = None,
    view_present: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The LMLS loss of one batch and its parts as floats.

    z_t, z_next, z_goal: (B, D) unit embeddings; actions: (B, |a|). Either
    negatives (B, M, |a|), or (M, |a|) shared by the batch (dataset mode), or
    pool (P, |a|) with pool_labels (B,) (pool mode). Dataset mode may add views
    (B, V, D), unit embeddings of negative frames, with view_present (B, V) bool
    (an absent one is left out of its sample's softmax).
    """
    if (negatives is None) == (pool is None):
        raise ValueError("pass either negatives (dataset mode) or pool + pool_labels (pool mode)")
    if views is not None and negatives is None:
        raise ValueError("view negatives need dataset negatives")
    positive = dynamics(z_t, actions)  # (B, D)
    parts = {}
    if negatives is not None:
        extra = (positive * z_goal).sum(-1, keepdim=True)  # (B, 1): the positive's logit, label 0
        if views is not None:
            cosines = (views * z_goal[:, None, :]).sum(-1)  # (B, V)
            present = torch.ones_like(cosines, dtype=torch.bool) if view_present is None else view_present
            if present.any():
                parts["view_cos"] = cosines.detach()[present].mean().item()
            extra = torch.cat([extra, cosines.masked_fill(~present, float("-inf"))], dim=1)
        candidates, labels = negatives, torch.zeros(len(z_t), dtype=torch.long, device=z_t.device)
    else:
        assert pool_labels is not None
        extra, candidates, labels = None, pool, pool_labels
    loss_distance, scores = info_nce(
        dynamics, z_t, candidates, z_goal, extra, labels, config.temperature, chunk=config.chunk
    )
    loss_dynamics = F.mse_loss(positive, z_next)
    loss = config.distance_weight * loss_distance + config.dynamics_weight * loss_dynamics
    with torch.no_grad():
        logits = scores if extra is None else torch.cat([extra, scores], dim=1)
        top1 = (logits.argmax(dim=1) == labels).float().mean()
    return loss, {
        "loss": loss.item(),
        "loss_distance": loss_distance.item(),
        "loss_dynamics": loss_dynamics.item(),
        "top1": top1.item(),
        **parts,
    }
