"""The `lmls bench` suites, declared as data: which cells each runs and how big their runs are.

A cell is one method trained (or, for `random` and `distance-only`, another
method's run evaluated) on one task's demonstrations with one trunk and one
training seed. A suite is a list of grids of cells and a budget: the
demonstration and evaluation sizes, epochs and steps its runs default to.

    table1      every method x push, pick-place, door-open, dial-turn (the paper's Table 1)
    scaling     LMLS, BC, IBC at 50-600 demonstrations on push and pick-place
    ablation    no dynamics loss; distance only; a random-init trunk instead of the pre-trained one
    multimodal  the obstacle push, demonstrations split left and right of the wall
    smoke       a tiny version of all of them (seconds per cell)
"""

from __future__ import annotations

from dataclasses import dataclass

from lmls.registry import Registry

__all__ = ["FULL", "PAPER_TASKS", "RELATED", "SMOKE", "SUITES", "Budget", "Cell", "Grid", "Suite"]

PAPER_TASKS = ("push", "pick-place", "door-open", "dial-turn")
RELATED = {"obstacle-push": "push"}
"""Tasks too close to another to pre-train a trunk on it: the obstacle push is a push."""


@dataclass(frozen=True)
class Cell:
    """One run of a suite: a method trained and evaluated on one task's demonstrations."""

    method: str
    """A name of lmls.methods.METHODS."""
    task: str
    """The suite's task name (the paper's push runs on the bench's --push-task)."""
    demos: int
    """Demonstrations collected for its training."""
    representation: str
    """Its trunk: pretrain, random or file."""
    seed: int
    """Training seed."""

    @property
    def group(self) -> tuple[str, str, int, str]:
        """Runs that differ only in seed are pooled."""
        return self.method, self.task, self.demos, self.representation


@dataclass(frozen=True)
class Grid:
    """Every combination of these methods, tasks and demonstration counts, for each training seed."""

    methods: tuple[str, ...]
    """Names of lmls.methods.METHODS."""
    tasks: tuple[str, ...]
    """Task names."""
    demos: tuple[int, ...]
    """Demonstration counts."""
    representation: str | None = None
    """The trunk of these cells; None: the bench's --representation."""


@dataclass(frozen=True)
class Budget:
    """How big a suite's runs are (every field can be overridden by the `lmls bench` option of its name)."""

    seeds: int
    """Training seeds per cell."""
    episodes: int
    """Evaluation episodes per run."""
    max_steps: int
    """Controller steps per evaluation episode."""
    image_size: int
    """Wrist-camera resolution of the demonstrations, pixels."""
    pretrain_demos: int
    """Demonstrations of each other task for a pre-trained trunk."""
    pretrain_steps: int
    """lmls pretrain steps per trunk."""
    lmls_epochs: int
    """LMLS epochs (frozen trunk, cached features)."""
    bc_epochs: int
    """BC epochs."""
    ibc_epochs: int
    """IBC epochs."""
    iql_steps: int
    """IQL gradient steps."""
    workers: int
    """Evaluation processes."""


FULL = Budget(
    seeds=3,
    episodes=50,
    max_steps=150,
    image_size=128,
    pretrain_demos=100,
    pretrain_steps=300,
    lmls_epochs=30,
    bc_epochs=200,
    ibc_epochs=100,
    iql_steps=20_000,
    workers=2,
)
SMOKE = Budget(
    seeds=1,
    episodes=2,
    max_steps=4,
    image_size=32,
    pretrain_demos=1,
    pretrain_steps=2,
    lmls_epochs=2,
    bc_epochs=2,
    ibc_epochs=2,
    iql_steps=20,
    workers=1,  # two 4-step episodes take less than starting a process
)


@dataclass(frozen=True)
class Suite:
    """What a suite runs and the budget it defaults to."""

    grids: tuple[Grid, ...]
    """Its cells, grid by grid, in the order they run."""
    budget: Budget
    """The sizes its runs default to."""

    def cells(self, representation: str, seeds: int) -> list[Cell]:
        """Every cell of the suite, in order, each once (a grid whose trunk is the bench's adds nothing twice)."""
        cells = [
            Cell(method, task, demos, grid.representation or representation, seed)
            for grid in self.grids
            for task in grid.tasks
            for demos in grid.demos
            for method in grid.methods
            for seed in range(seeds)
        ]
        return list(dict.fromkeys(cells))


SUITES: Registry[Suite] = Registry("suite")
SUITES.add("table1", Suite((Grid(("lmls", "bc", "ibc", "iql", "random"), PAPER_TASKS, (100,)),), FULL))
SUITES.add("scaling", Suite((Grid(("lmls", "bc", "ibc"), ("push", "pick-place"), (50, 100, 200, 400, 600)),), FULL))
SUITES.add(
    "ablation",
    Suite(
        (
            Grid(("lmls", "lmls-nodyn", "distance-only"), PAPER_TASKS, (100,)),
            Grid(("lmls",), PAPER_TASKS, (100,), representation="random"),
        ),
        FULL,
    ),
)
SUITES.add("multimodal", Suite((Grid(("lmls", "bc", "iql", "random"), ("obstacle-push",), (100,)),), FULL))
SUITES.add(
    "smoke",
    Suite(
        (
            Grid(("lmls", "bc", "ibc", "iql"), ("push",), (4,)),
            Grid(("lmls-nodyn", "distance-only"), ("push",), (4,)),
            Grid(("lmls",), ("push",), (4,), representation="random"),
            Grid(("lmls", "bc"), ("obstacle-push",), (2,)),
        ),
        SMOKE,
    ),
)
