"""The baselines `lmls baseline <method>` trains: one registry, so the CLI lists exactly what exists.

bc   behaviour cloning (MSE on the action), lmls.training.policy_trainer
ibc  implicit BC (energy model, InfoNCE over counter-examples), lmls.training.policy_trainer
iql  implicit Q-learning with d3rlpy on embeddings and sparse event rewards, lmls.training.iql
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from lmls.registry import Registry
from lmls.training.iql import IQLTrainConfig, train_iql
from lmls.training.policy_trainer import BCConfig, IBCConfig, train_policy
from lmls.training.trainer import TrainResult

__all__ = ["BASELINES", "Baseline"]


@dataclass(frozen=True)
class Baseline:
    """A baseline method: its config type, its training function and a one-line summary."""

    config: type
    train: Callable[[Any], TrainResult]
    summary: str


BASELINES: Registry[Baseline] = Registry("baseline")
BASELINES.add("bc", Baseline(BCConfig, train_policy, "behaviour cloning: regress the action from (image, goal)"))
BASELINES.add("ibc", Baseline(IBCConfig, train_policy, "implicit BC: an action energy trained with InfoNCE"))
BASELINES.add("iql", Baseline(IQLTrainConfig, train_iql, "offline RL: d3rlpy IQL on embeddings, sparse rewards"))
