"""The latent dynamics model F(i, a) -> i_{t+1}.

    F: [i; a] -> Linear(D + |a|, 128) -> ReLU -> Linear(128, 128) -> ReLU -> Linear(128, D), L2-normalised
                                                                              (paper, supplement)

The first layer of F is stored split, W [i; a] = W_i i + W_a a, so scoring one
image against N candidate actions computes W_i i once and W_a a once per
candidate set: `forward_candidates` is the planner's hot path, and
`candidate_terms` gives InfoNCE's fused loss (`lmls.training.info_nce`) the
same split.
Actions are standardised with dataset statistics (buffers) before entering F.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Dynamics"]


class Dynamics(nn.Module):
    """F(i, a): the next embedding after action a from embedding i."""

    def __init__(self, embedding_dim: int = 128, action_dim: int = 3, hidden_dim: int = 128) -> None:
        super().__init__()
        self.embedding_dim = embedding_dim
        self.action_dim = action_dim
        self.embed_in = nn.Linear(embedding_dim, hidden_dim)
        self.action_in = nn.Linear(action_dim, hidden_dim, bias=False)
        self.rest = nn.Sequential(
            nn.ReLU(), nn.Linear(hidden_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, embedding_dim)
        )
        self.register_buffer("action_mean", torch.zeros(action_dim))
        self.register_buffer("action_std", torch.ones(action_dim))
        with torch.no_grad():  # initialise like one nn.Linear(D + |a|, hidden) would be
            joint = nn.Linear(embedding_dim + action_dim, hidden_dim)
            self.embed_in.weight.copy_(joint.weight[:, :embedding_dim])
            self.embed_in.bias.copy_(joint.bias)
            self.action_in.weight.copy_(joint.weight[:, embedding_dim:])

    def set_action_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Standardise actions with these per-dimension statistics."""
        self.action_mean.copy_(mean)
        self.action_std.copy_(std.clamp_min(1e-8))

    def action_features(self, actions: torch.Tensor) -> torch.Tensor:
        """(..., |a|) -> (..., hidden): the action's share of the first layer (precomputable)."""
        return self.action_in((actions - self.action_mean) / self.action_std)

    def forward(self, embeddings: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """(B, D), (B, |a|) -> (B, D) unit predicted next embeddings."""
        return self.forward_features(embeddings, self.action_features(actions))

    def forward_features(self, embeddings: torch.Tensor, action_features: torch.Tensor) -> torch.Tensor:
        """F with the actions' first-layer share precomputed: (B, D), (B, hidden) -> (B, D)."""
        return F.normalize(self.rest(self.embed_in(embeddings) + action_features), dim=-1)

    def forward_candidates(self, embeddings: torch.Tensor, action_features: torch.Tensor) -> torch.Tensor:
        """Every embedding with every candidate: (B, D), (N, hidden) or (B, N, hidden) -> (B, N, D)."""
        hidden = self.embed_in(embeddings)[:, None, :] + action_features  # (B, N, hidden)
        return F.normalize(self.rest(hidden), dim=-1)

    def candidate_terms(self, embeddings: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """F's layers as scoring many candidates uses them: W_i i + b_i (B, hidden), the standardised actions,
        W_a (hidden, |a|), then the second and third layers' weights and biases."""
        _, second, _, third = self.rest
        standardised = (actions - self.action_mean) / self.action_std
        weights = (second.weight, second.bias, third.weight, third.bias)
        return self.embed_in(embeddings), standardised, self.action_in.weight, *weights
