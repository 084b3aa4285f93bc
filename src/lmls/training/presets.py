"""Named sets of training defaults: `paper` (the paper's supplement) and `cpu` (the recipe the bench and `lmls demo`
run), torch-free like the configs they override.

    apply_preset(LMLSConfig(run=RunConfig(dataset=path)), "cpu")

`lmls train` applies one before parsing its options, so options given on the command line win.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from lmls.data.config import GoalMode
from lmls.errors import UnknownNameError
from lmls.training.config import TrainMode

__all__ = ["CPU_EPOCHS", "PRESETS", "apply_preset", "set_fields"]

# Overrides by dotted field name, per method. `paper` is the paper's supplement (every weight trains, a GPU job);
# `cpu` is the frozen-trunk recipe the bench suites and `lmls demo` run (docs/LEARNING.md measures each lever).
CPU_EPOCHS = 40
"""LMLS epochs of the `cpu` preset."""
_CPU_RUN = {
    "run.mode": TrainMode.FROZEN,
    "run.stride": 2,
    "run.goal": GoalMode.LATER,
    "run.encoder.pool_grid": 4,
    "run.augment.input_size": 128,
}
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {
        "lmls": {"run.mode": TrainMode.FINETUNE},
        "bc": {"run.mode": TrainMode.FINETUNE},
        "ibc": {"run.mode": TrainMode.FINETUNE},
        "iql": {},  # IQL trains on frozen features (the paper's supplement: 500k steps)
    },
    "cpu": {
        "lmls": {**_CPU_RUN, "optim.epochs": CPU_EPOCHS, "sampler.negatives": 256, "loss.temperature": 0.1},
        "bc": dict(_CPU_RUN),
        "ibc": {**_CPU_RUN, "optim.epochs": 100, "negatives": 1024, "temperature": 0.1},
        "iql": {**{k: v for k, v in _CPU_RUN.items() if k != "run.goal"}, "steps": 20_000},
    },
}


def _replace(config: Any, path: list[str], value: Any) -> Any:
    if len(path) == 1:
        return dataclasses.replace(config, **{path[0]: value})
    return dataclasses.replace(config, **{path[0]: _replace(getattr(config, path[0]), path[1:], value)})


def set_fields(config: Any, values: dict[str, Any]) -> Any:
    """A copy of `config` with fields named by dotted paths (`"loss.temperature"`, `"run.stride"`) set."""
    for name, value in values.items():
        config = _replace(config, name.split("."), value)
    return config


def apply_preset(config: Any, preset: str) -> Any:
    """`config` (any method's) with `preset`'s overrides applied; fields the preset does not name are kept."""
    if preset not in PRESETS:
        raise UnknownNameError("preset", preset, list(PRESETS))
    return set_fields(config, PRESETS[preset][config.method])
