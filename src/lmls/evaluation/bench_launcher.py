"""`lmls bench --launcher submitit`: each cell of the suite as a job through submitit (SLURM on a cluster).

Every job runs `run_bench` on its one cell (the --tasks, --methods, --demos, --representations and --train-seeds
filters narrowed to it) with the invocation's other options, so a job does exactly what a local invocation does
for that cell: it reuses and makes the same stage folders under --work, and adds its run to the results folder
under the folder's lock, as concurrent local invocations do. Stages that several cells share (a dataset, a
trunk, a run) are made by the first job to reach them while the others wait on the stage's lock. The launching
process submits the cells the folder does not record yet, waits for every job, names those that failed, and
writes the report.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from lmls.errors import ConfigError, LmlsError

if TYPE_CHECKING:
    from lmls.evaluation.bench import BenchConfig
    from lmls.evaluation.suites import Cell

__all__ = ["SubmititConfig", "launch"]

log = logging.getLogger(__name__)


@dataclass
class SubmititConfig:
    """Where and how --launcher submitit runs the cells' jobs (submitit's AutoExecutor)."""

    submitit_folder: Path | None = None
    """submitit's job files and logs (None: <results folder>/submitit)."""
    cluster: Literal["auto", "slurm", "local", "debug"] = "auto"
    """auto: SLURM where `sbatch` is on the PATH, else each job a local process; local: local processes (what
    the tests use); debug: in this process, one after another."""
    slurm_partition: str | None = None
    """SLURM partition (None: the cluster's default)."""
    timeout_min: int = 720
    """Wall-clock limit of one cell's job, minutes."""
    cpus_per_task: int = 2
    """CPU cores of one cell's job."""
    mem_gb: float = 16.0
    """Memory of one cell's job, GB."""
    gpus_per_node: int = 0
    """GPUs of one cell's job (the bench's frozen-trunk recipe needs none)."""
    array_parallelism: int = 64
    """Most cells running at once (SLURM's job-array limit)."""


def _cell_config(config: BenchConfig, cell: Cell) -> BenchConfig:
    """The invocation narrowed to one cell, run locally inside its job."""
    return dataclasses.replace(
        config,
        launcher="local",
        tasks=(cell.task,),
        methods=(cell.method,),
        demos=(cell.demos,),
        representations=(cell.representation,),
        train_seeds=(cell.seed,),
        progress=False,
        plan=False,
    )


def run_cell(config: BenchConfig) -> str:
    """A job's work: the bench on its one cell; returns the results folder."""
    from lmls.evaluation.bench import run_bench

    return str(run_bench(config))


def _submitit() -> Any:
    try:
        import submitit
    except ImportError as err:
        raise ConfigError(f"--launcher submitit needs submitit ({err}): pip install 'lmls[cluster]'") from None
    return submitit


def _executor(config: BenchConfig, folder: Path) -> Any:
    submitit = _submitit()
    options = config.submitit
    cluster = None if options.cluster == "auto" else options.cluster
    if cluster is None and shutil.which("sbatch") is None:
        cluster = "local"
    executor = submitit.AutoExecutor(folder=folder, cluster=cluster)
    parameters = {
        "name": f"lmls-bench-{config.suite}",
        "timeout_min": options.timeout_min,
        "cpus_per_task": options.cpus_per_task,
        "mem_gb": options.mem_gb,
        "gpus_per_node": options.gpus_per_node,
    }
    if executor.cluster == "slurm":
        parameters |= {"slurm_array_parallelism": options.array_parallelism}
        if options.slurm_partition:
            parameters["slurm_partition"] = options.slurm_partition
    executor.update_parameters(**parameters)
    return executor


def launch(config: BenchConfig) -> Path:
    """Submits every chosen cell the results folder does not record yet as a job, waits for them, then writes the
    report; raises LmlsError naming the cells whose jobs failed (the others' runs are kept)."""
    from lmls.evaluation.bench import _earlier, _identity, _to_run, resolve, results_folder, run_bench, select_cells
    from lmls.evaluation.bench_folder import check_folder

    if config.launcher != "submitit":
        raise ConfigError(f"launch runs --launcher submitit, got {config.launcher!r}")
    _submitit()  # refused before the folder is touched where it is missing
    bench = resolve(config)
    out = results_folder(config)
    check_folder(out, _identity(bench))
    cells = _to_run(config, select_cells(bench), _earlier(out).get("runs", []))
    folder = config.submitit.submitit_folder or out / "submitit"
    if cells:
        executor = _executor(config, folder)
        with executor.batch():
            jobs = [executor.submit(run_cell, _cell_config(config, cell)) for cell in cells]
        log.warning("submitted %d cells as %s jobs (logs in %s)", len(jobs), executor.cluster, folder)
        failed = []
        for cell, job in zip(cells, jobs, strict=True):
            try:
                job.result()
            except Exception as err:  # submitit re-raises the job's error, or says it died
                last = str(err).strip().splitlines()[-1] if str(err).strip() else type(err).__name__
                failed.append(
                    f"{cell.method} {cell.task} {cell.demos} {cell.representation} s{cell.seed} "
                    f"(job {job.job_id}: {last})"
                )
        if failed:
            raise LmlsError(f"{len(failed)} of {len(cells)} cells failed, their logs in {folder}: " + "; ".join(failed))
    return run_bench(dataclasses.replace(config, launcher="local"))  # every cell recorded: writes the report
