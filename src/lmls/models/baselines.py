"""The baselines' networks (paper, supplement): BC and IBC on the same ResNet-18 trunk as LMLS.

Goal conditioning, the same for every goal-conditioned baseline: the trunk
features of the current image and of the goal image are standardised with
training statistics and concatenated, [f(I_t); f(I_g)] (2F values).

    BC:   [f_t; f_g] -> Linear(2F, 512) -> ReLU -> Linear(512, 256) -> ReLU -> Linear(256, 128) -> ReLU
                     -> Linear(128, |a|)                       (the paper's 4-layer 512-256-128-|a| MLP)
          trained with MSE on standardised actions.
    IBC:  image embedding  e = normalise(Linear(2F, 128) [f_t; f_g])        (a 1-layer projection head)
          action embedding h = normalise(MLP |a| -> 32 -> 64 -> 128)(a)
          energy E(a | I_t, I_g) = -cos(e, h) / temperature, trained with InfoNCE against sampled actions.

    IQL:  s = [P f_t; P f_g], the standardised features projected onto their first principal components,
          -> d3rlpy's actor (built and trained by d3rlpy, held here so one checkpoint has every weight).

All carry the trunk (so a checkpoint is self-contained) and a gripper
classifier G (one linear layer on the standardised current features), trained
on the same labelled frames as LMLS's G.
"""

from __future__ import annotations

import types

import torch
import torch.nn.functional as F
from torch import nn

from lmls.errors import LmlsError
from lmls.models.encoder import Trunk, std_floor
from lmls.models.gripper import GripperClassifier

__all__ = ["BCPolicy", "GoalInputs", "IBCEnergy", "IQLPolicy", "import_d3rlpy", "make_policy_network"]


class GoalInputs(nn.Module):
    """Standardised trunk features of the current and goal images, concatenated: (B, 2F)."""

    def __init__(self, feature_dim: int) -> None:
        super().__init__()
        self.feature_dim = feature_dim
        self.register_buffer("feature_mean", torch.zeros(feature_dim))
        self.register_buffer("feature_std", torch.ones(feature_dim))

    def set_feature_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Standardise with these statistics (std floored: `std_floor`)."""
        self.feature_mean.copy_(mean)
        self.feature_std.copy_(std_floor(std))

    def standardize(self, features: torch.Tensor) -> torch.Tensor:
        return (features - self.feature_mean) / self.feature_std

    def forward(self, features: torch.Tensor, goal_features: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.standardize(features), self.standardize(goal_features)], dim=-1)


class _GoalConditioned(nn.Module):
    """Trunk, goal inputs, action statistics and G: what BC and IBC share."""

    def __init__(self, trunk: Trunk, action_dim: int) -> None:
        super().__init__()
        self.trunk = trunk
        self.action_dim = action_dim
        self.inputs = GoalInputs(trunk.feature_dim)
        self.gripper = GripperClassifier(trunk.feature_dim)
        self.register_buffer("action_mean", torch.zeros(action_dim))
        self.register_buffer("action_std", torch.ones(action_dim))

    def set_action_stats(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.action_mean.copy_(mean)
        self.action_std.copy_(std.clamp_min(1e-8))

    def standardize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        return (actions - self.action_mean) / self.action_std

    def gripper_logits(self, features: torch.Tensor) -> torch.Tensor:
        """(B, F) trunk features of the current image -> (B,) logits of closing."""
        return self.gripper(self.inputs.standardize(features))


class BCPolicy(_GoalConditioned):
    """pi(I_t, I_g) -> a_t, regressed with MSE."""

    def __init__(self, trunk: Trunk, action_dim: int, hidden: tuple[int, ...] = (512, 256, 128)) -> None:
        super().__init__(trunk, action_dim)
        layers: list[nn.Module] = []
        width = 2 * trunk.feature_dim
        for size in hidden:
            layers += [nn.Linear(width, size), nn.ReLU()]
            width = size
        layers.append(nn.Linear(width, action_dim))
        self.mlp = nn.Sequential(*layers)

    def forward(self, features: torch.Tensor, goal_features: torch.Tensor) -> torch.Tensor:
        """(B, F), (B, F) trunk features -> (B, |a|) standardised actions."""
        return self.mlp(self.inputs(features, goal_features))

    def actions(self, features: torch.Tensor, goal_features: torch.Tensor) -> torch.Tensor:
        """(B, |a|) actions in the dataset's units."""
        return self(features, goal_features) * self.action_std + self.action_mean


class IBCEnergy(_GoalConditioned):
    """E(a | I_t, I_g) = -cos(image embedding, action embedding) / temperature; low is good."""

    def __init__(self, trunk: Trunk, action_dim: int, embedding_dim: int = 128, temperature: float = 0.1) -> None:
        super().__init__(trunk, action_dim)
        self.temperature = temperature
        self.image_head = nn.Linear(2 * trunk.feature_dim, embedding_dim)
        self.action_encoder = nn.Sequential(
            nn.Linear(action_dim, 32), nn.ReLU(), nn.Linear(32, 64), nn.ReLU(), nn.Linear(64, embedding_dim)
        )

    def image_embedding(self, features: torch.Tensor, goal_features: torch.Tensor) -> torch.Tensor:
        """(B, F), (B, F) -> (B, D) unit embeddings."""
        return F.normalize(self.image_head(self.inputs(features, goal_features)), dim=-1)

    def action_embedding(self, actions: torch.Tensor) -> torch.Tensor:
        """(..., |a|) actions in dataset units -> (..., D) unit embeddings."""
        return F.normalize(self.action_encoder(self.standardize_actions(actions)), dim=-1)

    def energies(self, image_embedding: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """(B, D) and (N, |a|) shared or (B, N, |a|) per-sample actions -> (B, N) energies."""
        h = self.action_embedding(actions)
        cos = image_embedding @ h.T if h.dim() == 2 else torch.einsum("bd,bnd->bn", image_embedding, h)
        return -cos / self.temperature


class IQLPolicy(nn.Module):
    """Trunk, goal inputs, projection, G and d3rlpy's actor: s_t = [P f_t; P f_g] -> a_t."""

    def __init__(self, trunk: Trunk, pca_dim: int, actor: nn.Module) -> None:
        super().__init__()
        self.trunk = trunk
        self.inputs = GoalInputs(trunk.feature_dim)
        self.gripper = GripperClassifier(trunk.feature_dim)
        self.register_buffer("pca_basis", torch.zeros(trunk.feature_dim, min(pca_dim, trunk.feature_dim)))
        self.actor = actor

    def observe(self, features: torch.Tensor, goal_features: torch.Tensor) -> torch.Tensor:
        """(B, F), (B, F) trunk features -> (B, 2k) observations."""
        project = self.inputs.standardize
        return torch.cat([project(features) @ self.pca_basis, project(goal_features) @ self.pca_basis], dim=-1)

    def gripper_logits(self, features: torch.Tensor) -> torch.Tensor:
        return self.gripper(self.inputs.standardize(features))


def make_policy_network(method: str, trunk: Trunk, action_dim: int, info: dict) -> nn.Module:
    """The BC or IBC network of a checkpoint's model info (`info`: what training stored under "model")."""
    if method == "bc":
        return BCPolicy(trunk, action_dim)
    if method == "ibc":
        return IBCEnergy(trunk, action_dim, int(info["embedding_dim"]), float(info["temperature"]))
    raise ValueError(f"no BC/IBC network for method {method!r}")


def import_d3rlpy() -> types.ModuleType:
    """d3rlpy (IQL's implementation), imported quietly: gym's import banner, d3rlpy's per-epoch info logs."""
    import contextlib
    import io
    import logging

    try:
        with contextlib.redirect_stderr(io.StringIO()):
            import d3rlpy
        import structlog

        structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    except ImportError:
        raise LmlsError(
            "IQL needs d3rlpy: pip install --no-deps d3rlpy==2.8.1 (its gymnasium==1.0 pin conflicts with "
            "metaworld's; lmls already depends on the rest of what it needs)"
        ) from None
    return d3rlpy
