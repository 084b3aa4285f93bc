"""Any checkpoint as a controller, with one call: `load_controller(path)`.

The checkpoint's config names the method that trained it (lmls, bc, ibc,
iql), so evaluation, benchmarks and the robot loop never special-case one.
`random` (random stored training actions) works with any checkpoint;
`neighbours` (the distance-only planner, no F) with any LMLS checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from lmls.control.controller import Controller
from lmls.control.lmls_planner import LMLSController, PlannerConfig
from lmls.control.neighbour_planner import NeighbourController
from lmls.control.policies import BCController, IBCController, IQLController, PolicyConfig
from lmls.control.random_actions import RandomController
from lmls.registry import Registry

__all__ = ["CONTROLLERS", "checkpoint_method", "load_controller"]

ControllerFactory = Callable[[Path, PlannerConfig, PolicyConfig, int], Controller]

CONTROLLERS: Registry[ControllerFactory] = Registry("controller")
CONTROLLERS.add("lmls", lambda path, planner, policy, seed: LMLSController.from_pretrained(path, planner))
CONTROLLERS.add("bc", lambda path, planner, policy, seed: BCController.from_pretrained(path, planner))
CONTROLLERS.add("ibc", lambda path, planner, policy, seed: IBCController.from_pretrained(path, policy, planner))
CONTROLLERS.add("iql", lambda path, planner, policy, seed: IQLController.from_pretrained(path, planner))
CONTROLLERS.add("neighbours", lambda path, planner, policy, seed: NeighbourController.from_pretrained(path, planner))
CONTROLLERS.add("random", lambda path, planner, policy, seed: RandomController.from_pretrained(path, seed))


def checkpoint_method(path: Path | str) -> str:
    """The method that wrote a checkpoint or run folder (lmls for checkpoints that predate the field)."""
    from lmls.training.checkpoint import load_checkpoint_config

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
    factory = CONTROLLERS.get(name)
    return factory(Path(path), planner or PlannerConfig(), policy or PolicyConfig(), seed)
