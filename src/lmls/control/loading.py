"""Any checkpoint as a controller, with one call: `load_controller(path)`.

The checkpoint's config names the method that trained it (lmls, bc, ibc,
iql), so evaluation, benchmarks and the robot loop never special-case one.
`random` (random stored training actions) works with any checkpoint;
`neighbours` (the distance-only planner, no F) with any LMLS checkpoint.
The registry names each controller's class by its module, so listing the
names (the CLI, config validation) imports no torch.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

from lmls.control.config import PlannerConfig, PolicyConfig
from lmls.control.controller import Controller
from lmls.registry import Registry

__all__ = ["CONTROLLERS", "ControllerEntry", "checkpoint_method", "load_controller"]


@dataclass(frozen=True)
class ControllerEntry:
    """A controller class (by "module:Class") and which of its loader's arguments it takes."""

    cls: str
    arguments: tuple[str, ...] = ("planner",)
    """Of planner, policy, seed: passed to `Class.from_pretrained(path, ...)` in this order."""

    def load(self, path: Path, planner: PlannerConfig, policy: PolicyConfig, seed: int) -> Controller:
        module, name = self.cls.split(":")
        given = {"planner": planner, "policy": policy, "seed": seed}
        return getattr(importlib.import_module(module), name).from_pretrained(path, *(given[a] for a in self.arguments))


CONTROLLERS: Registry[ControllerEntry] = Registry("controller")
CONTROLLERS.add("lmls", ControllerEntry("lmls.control.lmls_planner:LMLSController"))
CONTROLLERS.add("bc", ControllerEntry("lmls.control.baseline_controllers:BCController"))
CONTROLLERS.add("ibc", ControllerEntry("lmls.control.baseline_controllers:IBCController", ("policy", "planner")))
CONTROLLERS.add("iql", ControllerEntry("lmls.control.baseline_controllers:IQLController"))
CONTROLLERS.add("neighbours", ControllerEntry("lmls.control.neighbour_planner:NeighbourController"))
CONTROLLERS.add("random", ControllerEntry("lmls.control.random_actions:RandomController", ("seed",)))


def checkpoint_method(path: Path | str) -> str:
    """The method that wrote a checkpoint or run folder (lmls for checkpoints that predate the field)."""
    from lmls.models.checkpoint import load_checkpoint_config

    return str(load_checkpoint_config(Path(path)).get("method", "lmls"))


def load_controller(
    path: Path | str,
    controller: str | None = None,
    planner: PlannerConfig | None = None,
    policy: PolicyConfig | None = None,
    seed: int = 0,
) -> Controller:
    """The controller of a checkpoint: its own method unless `controller` names another (e.g. random)."""
    name = controller or checkpoint_method(path)
    return CONTROLLERS.get(name).load(Path(path), planner or PlannerConfig(), policy or PolicyConfig(), seed)
