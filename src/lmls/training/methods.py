"""The training methods `lmls train --method` knows: one registry entry each, torch-free until one trains.

lmls  the paper's method: encoder, dynamics F and distance (InfoNCE), lmls.training.trainer
bc    behaviour cloning (MSE on the action), lmls.training.policy_trainer
ibc   implicit BC (energy model, InfoNCE over counter-examples), lmls.training.policy_trainer
iql   implicit Q-learning with d3rlpy on embeddings and sparse event rewards, lmls.training.iql
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from lmls.registry import Registry
from lmls.training.config import BCConfig, IBCConfig, IQLConfig, LMLSConfig

__all__ = ["METHODS", "Method"]


@dataclass(frozen=True)
class Method:
    """A training method: its config type, where its training function lives, and a one-line summary."""

    config: type
    trainer: str
    """"module:function" that trains a config of this type (imported only when a run starts)."""
    summary: str

    def train(self, config: Any) -> Any:
        """Runs the method's training on `config`; returns its TrainResult."""
        module, function = self.trainer.split(":")
        return getattr(importlib.import_module(module), function)(config)


METHODS: Registry[Method] = Registry("method")
METHODS.add(
    "lmls",
    Method(LMLSConfig, "lmls.training.trainer:train", "the encoder, dynamics F and gripper G with the LMLS loss"),
)
METHODS.add(
    "bc",
    Method(BCConfig, "lmls.training.policy_trainer:train_policy", "behaviour cloning: the action from (image, goal)"),
)
METHODS.add(
    "ibc",
    Method(IBCConfig, "lmls.training.policy_trainer:train_policy", "implicit BC: an action energy, InfoNCE"),
)
METHODS.add(
    "iql",
    Method(IQLConfig, "lmls.training.iql:train_iql", "offline RL: d3rlpy IQL on embeddings, sparse rewards"),
)
