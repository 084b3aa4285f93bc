"""Data-parallel training with PyTorch's own engine: torchrun, DistributedDataParallel, NCCL or gloo.

    torchrun --nproc-per-node 4 -m lmls train runs/push ...     # one node, four processes (GPUs or CPU)
    torchrun --nnodes 2 --node-rank 0 --master-addr HOST --nproc-per-node 8 -m lmls train ...
    lmls train runs/push --processes 2 ...                      # lmls starts the local processes itself

Every process draws the same global batch (the sampler, the augmentation and
the negatives use one seed everywhere) and computes the loss on its share of
it; each share's loss is weighted by its size / the global batch, so the
gradients DDP averages are the single-process gradients of the global batch up
to float rounding. Only rank 0 logs and writes checkpoints. A resume may use a
different number of processes: every piece of state is global.

Frozen mode (the CPU default) has no batch norm in the graph, so its results
match single-process training exactly up to float tolerance. In fine-tune mode
on GPUs the trunk's batch norm becomes SyncBatchNorm, so batch statistics are
those of the global batch; on CPUs (gloo) they are each process's own.
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist

from lmls.errors import ConfigError, LmlsError

__all__ = [
    "DistributedError",
    "World",
    "check",
    "guarded",
    "launch_local",
    "main_first",
    "mean_over_world",
    "resolve_device",
    "setup_world",
    "share",
    "wrap",
]

log = logging.getLogger(__name__)


class DistributedError(LmlsError):
    """A peer process failed, stopped answering, or the processes disagree."""


@dataclass(frozen=True)
class World:
    """This process's place among the training processes."""

    device: torch.device
    """This process's device (cuda:<local_rank> on GPUs)."""
    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.size > 1

    @property
    def main(self) -> bool:
        """Rank 0: the process that logs and writes checkpoints."""
        return self.rank == 0


def resolve_device(name: str) -> torch.device:
    """The torch device of cuda, cpu or auto (cuda when present)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def setup_world(device: str, timeout_s: float) -> World:
    """Joins the process group torchrun (or `launch_local`) described in the environment; a single
    process without one. NCCL on CUDA, gloo on CPU; collectives fail after `timeout_s` instead of hanging."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size <= 1:
        return World(device=resolve_device(device))
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    chosen = resolve_device(device)
    if chosen.type == "cuda":
        chosen = torch.device("cuda", local_rank)
        torch.cuda.set_device(chosen)
    backend = "nccl" if chosen.type == "cuda" else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout_s))
    return World(chosen, rank, size, local_rank)


def share(count: int, world: World) -> np.ndarray:
    """Indices of this process's share of `count` items: contiguous, sizes differing by at most one."""
    return np.array_split(np.arange(count), world.size)[world.rank]


def check(world: World, value: int, what: str) -> None:
    """Raises DistributedError unless every process holds the same `value` (e.g. a resumed epoch)."""
    if not world.distributed:
        return
    values = [None] * world.size
    guarded(world, lambda: dist.all_gather_object(values, value), f"comparing {what}")
    if len(set(values)) > 1:
        raise DistributedError(f"the processes disagree on {what}: {values}; start them from the same run folder")


_COMMUNICATION = re.compile(r"gloo|nccl|timed? ?out|connection|peer|socket|store", re.IGNORECASE)
"""What torch's messages say when a collective failed because of another process."""


def guarded(world: World, call, what: str):
    """Runs a collective; a peer that died or stopped answering becomes a DistributedError naming the rank."""
    try:
        return call()
    except (RuntimeError, dist.DistBackendError) as err:
        if not isinstance(err, dist.DistBackendError) and not _COMMUNICATION.search(str(err)):
            raise  # an error of the step itself, not of the other processes
        raise DistributedError(
            f"rank {world.rank} of {world.size}: {what} failed ({str(err).splitlines()[0]}); another process "
            "probably died or stopped answering: see its log; the run can resume from checkpoints/last"
        ) from None


def mean_over_world(values: dict[str, float], weight: float, world: World) -> dict[str, float]:
    """Weighted mean over processes of float metrics (`weight`: this process's share of the batch)."""
    if not world.distributed:
        return values
    keys = sorted(values)
    tensor = torch.tensor([values[k] * weight for k in keys] + [weight], dtype=torch.float64)
    guarded(world, lambda: dist.all_reduce(tensor), "averaging metrics")
    return {k: float(tensor[i] / tensor[-1]) for i, k in enumerate(keys)}


class _Objective(torch.nn.Module):
    """What DDP wraps: the model, with a forward that runs one training step's loss closure.

    The closure reaches the model's parts (head, dynamics, gripper, the trunk in fine-tune
    mode) directly; calling it inside this forward is what lets DDP prepare and run its
    gradient all-reduce for every trainable parameter."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, step: Callable[[], tuple[torch.Tensor, dict[str, float]]]):
        return step()


def wrap(
    model: torch.nn.Module, world: World, unused_parameters: bool
) -> Callable[[Callable[[], tuple[torch.Tensor, dict[str, float]]]], tuple[torch.Tensor, dict[str, float]]]:
    """objective(step) -> step()'s (loss, parts): plain in one process, through DistributedDataParallel in several."""
    if not world.distributed:
        return lambda step: step()
    from torch.nn.parallel import DistributedDataParallel

    device_ids = [world.device.index] if world.device.type == "cuda" else None
    ddp = guarded(
        world,
        lambda: DistributedDataParallel(
            _Objective(model), device_ids=device_ids, broadcast_buffers=False, find_unused_parameters=unused_parameters
        ),
        "broadcasting the initial weights",
    )
    return lambda step: guarded(world, lambda: ddp(step), "the forward pass")


@contextlib.contextmanager
def main_first(world: World, hours: float = 6.0) -> Iterator[None]:
    """Rank 0 runs the block first (e.g. building a cache), the others after it, so no two build one file.

    The wait uses its own gloo group with a timeout of `hours`: a feature cache can take long."""
    if not world.distributed:
        yield
        return
    timeout = datetime.timedelta(hours=hours)
    group = guarded(world, lambda: dist.new_group(backend="gloo", timeout=timeout), "making the cache-wait group")
    if not world.main:
        guarded(world, lambda: dist.barrier(group=group), "waiting for rank 0's caches")
    yield
    if world.main:
        guarded(world, lambda: dist.barrier(group=group), "waiting for the other processes")


def finish(world: World) -> None:
    if world.distributed and dist.is_initialized():
        dist.destroy_process_group()


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _worker(rank: int, size: int, port: int, train: Callable[[object], object], config: object) -> None:
    os.environ.update(
        {"RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(size), "LOCAL_WORLD_SIZE": str(size)}
    )
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    train(config)


def launch_local(train: Callable[[object], object], config: object, processes: int) -> None:
    """Runs `train(config)` in `processes` local processes (torch.multiprocessing), as torchrun would; `train`
    is a module-level function (the processes are spawned, so it travels by name)."""
    import torch.multiprocessing as mp

    if processes < 2:
        raise ConfigError(f"processes must be >= 2 to launch, got {processes}")
    try:
        mp.start_processes(
            _worker, args=(processes, _free_port(), train, config), nprocs=processes, start_method="spawn"
        )
    except mp.ProcessRaisedException as err:
        message = str(err).strip().splitlines()[-1]
        raise DistributedError(f"a training process failed: {message}") from None
    except mp.ProcessExitedException as err:
        raise DistributedError(f"a training process died: {err}") from None
