"""Every method lmls trains or evaluates: one registry entry each, the single source of truth.

An entry holds what `lmls train --method`, `lmls eval`, `lmls bench` and
`lmls demo` need: its training config and trainer, the controller that runs
its checkpoints, and which bench settings size its run. Ablations and
controller-only baselines are entries too: `lmls-nodyn` trains LMLS without
the dynamics loss; `distance-only` and `random` evaluate another entry's run
with another controller. Nothing here imports torch: a trainer is named by
"module:function" and imported when a run starts.

    lmls           the paper's method: encoder, dynamics F and distance (InfoNCE), gripper G
    lmls-nodyn     the same without the dynamics loss (ablation)
    distance-only  lmls-nodyn's run planned without F: recorded next states scored by d (ablation)
    bc             behaviour cloning (MSE on the action)
    ibc            implicit BC (an energy over actions, InfoNCE over counter-examples)
    iql            implicit Q-learning (d3rlpy) on embeddings with sparse event rewards
    random         random training actions, drawn from the lmls run's candidates
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any

from lmls.registry import Registry
from lmls.training.config import BCConfig, IBCConfig, IQLConfig, LMLSConfig

__all__ = ["METHODS", "Method", "trainable_methods"]


@dataclass(frozen=True)
class Method:
    """One method: how it trains (or whose run it evaluates) and how it is evaluated."""

    summary: str
    """One line for lists and help."""
    config: type | None = None
    """Its training config; None for a method that evaluates another method's run (`evaluates`)."""
    trainer: str = ""
    """"module:function" that trains a config of this type."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Training config fields (dotted names) this method sets on top of its config's defaults and preset."""
    evaluates: str | None = None
    """The method whose run this one evaluates with its own controller (it trains nothing itself)."""
    controller: str | None = None
    """The controller (lmls.control.loading.CONTROLLERS) that runs its checkpoints; None: the checkpoint's own."""
    budget: dict[str, str] = field(default_factory=dict)
    """`lmls bench`: training config field (dotted) -> the BenchConfig field that sets it."""
    plans_with_distance: bool = False
    """Its controller computes d(i_t, i_g) at every step, so the planner's stop distance lambda applies."""

    def train(self, config: Any) -> Any:
        """Runs the method's training on `config`; returns its TrainResult."""
        module, function = self.trainer.split(":")
        return getattr(importlib.import_module(module), function)(config)


_LMLS_BUDGET = {"optim.epochs": "lmls_epochs", "sampler.negatives": "negatives", "loss.temperature": "temperature"}

METHODS: Registry[Method] = Registry("method")
METHODS.add(
    "lmls",
    Method(
        "the encoder, dynamics F and gripper G with the LMLS loss",
        LMLSConfig,
        "lmls.training.trainer:train",
        budget=_LMLS_BUDGET,
        plans_with_distance=True,
    ),
)
METHODS.add(
    "lmls-nodyn",
    Method(
        "LMLS without the dynamics loss (the ablation's training)",
        LMLSConfig,
        "lmls.training.trainer:train",
        overrides={"loss.dynamics_weight": 0.0},
        budget=_LMLS_BUDGET,
        plans_with_distance=True,
    ),
)
METHODS.add(
    "distance-only",
    Method(
        "lmls-nodyn's run planned without F: recorded next states scored by the distance",
        evaluates="lmls-nodyn",
        controller="neighbours",
        plans_with_distance=True,
    ),
)
METHODS.add(
    "bc",
    Method(
        "behaviour cloning: the action from (image, goal)",
        BCConfig,
        "lmls.training.policy_trainer:train_bc",
        budget={"optim.epochs": "bc_epochs"},
    ),
)
METHODS.add(
    "ibc",
    Method(
        "implicit BC: an action energy, InfoNCE over counter-examples",
        IBCConfig,
        "lmls.training.policy_trainer:train_ibc",
        budget={"optim.epochs": "ibc_epochs", "negatives": "ibc_negatives", "temperature": "temperature"},
    ),
)
METHODS.add(
    "iql",
    Method(
        "offline RL: d3rlpy IQL on embeddings, sparse rewards",
        IQLConfig,
        "lmls.training.iql:train_iql",
        budget={"steps": "iql_steps"},
    ),
)
METHODS.add(
    "random",
    Method("random training actions, from the lmls run's candidates", evaluates="lmls", controller="random"),
)


def trainable_methods() -> list[str]:
    """The methods with a training config of their own (what `lmls train --method` takes)."""
    return [name for name in METHODS if METHODS.get(name).config is not None]
