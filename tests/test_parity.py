"""Golden parity: with fixed seeds, LMLS, BC, IBC and IQL train to these exact checkpoints, and `lmls eval`
gives these exact records.

tests/fixtures/parity.json holds, for every case below, what the code produced when the fixture was made:
for every tensor of checkpoints/last (and checkpoints/best) its dtype, shape, sha256 of its bytes and float64
sum and sum of squares; the checkpoint's "epoch" and "model" (the model info the controllers load); the last
line of metrics.jsonl (wall-clock times dropped, 6 significant digits); and for the evaluation cases the
deterministic part of eval_info.json (every per-episode record with its per-step trace; wall-clock times,
paths, argv and the echoed config dropped).

The fixture holds one record per machine it was made on (`machines`), each the same code's results there (a
record may lack cases that changed since it was made: a case is compared with the records that hold it).
The guarantee depends on the machine:
- a fingerprint the fixture holds (CPU model and vector flags, torch, numpy and MuJoCo versions, torch's
  thread count): every tensor is bit-identical (sha256), every recorded value is equal, and so is the input
  dataset's digest;
- another fingerprint: it is compared with the record of the nearest machine (the same vector capability,
  torch's AVX2 or AVX512 kernels, where one is held: a training run's weights drift apart between the two
  over a few hundred steps, far beyond any tolerance). Floating-point kernels differ between CPUs and thread
  counts, so each tensor's sum
  and sum of squares must agree to rtol 1e-4 (the sum also to 1e-4 of the tensor's L2 norm, as a sum may
  cancel to about zero), and every other number to rtol 1e-3 / atol 1e-4, leaving out the dataset digest and
  the argmax/threshold metrics (top1, accuracy), which near-ties flip; the assertion messages say which check
  ran. `OMP_NUM_THREADS=1` runs this check on the fixture's own machine.

Each case's settings are a plain dict (stored in the fixture too, and checked against it); one builder
function per method turns them into that method's config. A change of the training API rewrites only the
builders: the settings and the fixture stay, and the test then says whether the new code trains the same.
Each case runs in its own folders and caches, so it gives the same record alone or after the others.

Regenerate the fixture only when a change is meant to change results:

    LMLS_UPDATE_PARITY=1 python -m pytest tests/test_parity.py -q

(the whole module, on the machine whose fingerprint it should record). The file then holds this machine
alone: the other machines' records describe the old code. To add a machine's record for the same code (its
results are meant to be the others', only its kernels differ), run the module there with
LMLS_UPDATE_PARITY=add: the other machines' records are kept.

A change that only reorders floating-point operations in some cases (a blocked kernel in place of autograd's
ops, the same function) changes their bits on every machine, but not their values beyond rounding. Re-record
those cases with `add` on the machines at hand, and list them under `rounding_changed` in the records of the
machines that are not: such a record's cases are compared with the tolerances above even on its own
fingerprint, until `add` records them there again (which drops them from the list).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import math
import os
import platform
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from lmls.config_io import flat_config
from lmls.data.inspect import digest
from lmls.envs.sim_camera import SimCameraConfig
from lmls.evaluation.config import EvalConfig
from lmls.evaluation.rollout import evaluate
from lmls.methods import METHODS
from lmls.sources.collect import CollectConfig, collect
from lmls.training.config import BCConfig, IBCConfig, IQLConfig, LMLSConfig
from lmls.training.iql import train_iql
from lmls.training.trainer import train
from test_baselines import sim_like_episode

from conftest import write_dataset

FIXTURE = Path(__file__).parent / "fixtures" / "parity.json"
UPDATE = os.environ.get("LMLS_UPDATE_PARITY", "") in ("1", "add")
ADD_MACHINE = os.environ.get("LMLS_UPDATE_PARITY", "") == "add"
"""LMLS_UPDATE_PARITY=1 rewrites the fixture for this machine alone; =add keeps the other machines' records."""

TENSOR_RTOL = 1e-4
VALUE_RTOL, VALUE_ATOL = 1e-3, 1e-4

# --- the cases: plain settings, one builder per method -----------------------------------------------------

LMLS_FROZEN = {
    "mode": "frozen",
    "encoding": "translation",
    "stride": 1,
    "epochs": 4,
    "batch_size": 8,
    "lr": 3e-3,
    "seed": 0,
    "views": 2,
    "candidates": 32,
    "gripper_frames": None,
    "keep_best": True,
    "negatives": 16,
    "shared_negatives": False,
    "goal": "later",
    "val_fraction": 0.34,
    "embedding_dim": 16,
    "pool_grid": 1,
    "input_size": 32,
}
LMLS_GRIPPER_SUBSET = {
    **LMLS_FROZEN,
    "encoding": "matrix",
    "stride": 2,
    "epochs": 3,
    "seed": 1,
    "gripper_frames": 10,
    "shared_negatives": True,
    "goal": "last",
    "pool_grid": 2,
}
BC = {
    "mode": "frozen",
    "encoding": "translation",
    "stride": 1,
    "epochs": 3,
    "batch_size": 8,
    "lr": 3e-3,
    "seed": 0,
    "views": 2,
    "candidates": 32,
    "gripper_frames": 10,
    "keep_best": True,
    "goal": "later",
    "val_fraction": 0.34,
    "pool_grid": 1,
    "input_size": 32,
}
IBC = {**BC, "gripper_frames": None, "goal": "last", "negatives": 32, "shared_negatives": False, "temperature": 0.1}
IQL = {
    "encoding": "translation",
    "stride": 1,
    "steps": 30,
    "steps_per_epoch": 10,
    "batch_size": 16,
    "learning_rate": 3e-4,
    "pca_dim": 8,
    "seed": 0,
    "views": 2,
    "candidates": 16,
    "gripper_frames": 10,
    "val_fraction": 0.34,
    "input_size": 32,
}
# Closed-loop evaluation on a tiny real Meta-World dataset: LMLS and BC trained briefly on it, then evaluated.
PUSH_COLLECT = {"task": "push-correct", "episodes": 2, "seed": 0, "image_size": 32, "tilt": 15.0}
EVAL_LMLS_TRAIN = {
    **LMLS_FROZEN,
    "stride": 2,
    "epochs": 2,
    "batch_size": 16,
    "lr": 1e-3,
    "candidates": 64,
    "negatives": 32,
    "val_fraction": 0.5,
}
EVAL_BC_TRAIN = {**BC, "stride": 2, "epochs": 2, "batch_size": 16, "lr": 1e-3, "gripper_frames": None}
EVAL = {
    **{"task": "push-correct", "episodes": 2, "split": "val", "goal": "replica"},
    **{"max_steps": 5, "workers": 1, "trace": True},
}


def train_policy(config):
    """BC or IBC, through the method registry (what lmls train --method runs)."""
    return METHODS.get(config.method).train(config)


def _run_fields(dataset: Path, out: Path, s: dict[str, Any]) -> dict[str, Any]:
    """The settings every method's run shares, by their command-line names."""
    shared = ("encoding", "stride", "seed", "views", "candidates", "gripper_frames", "val_fraction", "input_size")
    return {
        "dataset": dataset,
        "out": out,
        "progress": False,
        "cache_dir": out.parent / "cache",
        **{k: s[k] for k in shared},
        **{k: s[k] for k in ("mode", "goal", "keep_best", "pool_grid") if k in s},
    }


def build_lmls(dataset: Path, out: Path, settings: dict[str, Any]) -> LMLSConfig:
    """`lmls train` (the LMLS model: R, F and G) with these settings."""
    s = settings
    fields = ("epochs", "batch_size", "lr", "negatives", "shared_negatives", "embedding_dim")
    return flat_config(LMLSConfig, **_run_fields(dataset, out, s), **{k: s[k] for k in fields})


def build_bc(dataset: Path, out: Path, settings: dict[str, Any]) -> BCConfig:
    """`lmls train --method bc` with these settings."""
    s = settings
    return flat_config(BCConfig, **_run_fields(dataset, out, s), **{k: s[k] for k in ("epochs", "batch_size", "lr")})


def build_ibc(dataset: Path, out: Path, settings: dict[str, Any]) -> IBCConfig:
    """`lmls train --method ibc` with these settings."""
    s = settings
    fields = ("epochs", "batch_size", "lr", "negatives", "shared_negatives", "temperature")
    return flat_config(IBCConfig, **_run_fields(dataset, out, s), **{k: s[k] for k in fields})


def build_iql(dataset: Path, out: Path, settings: dict[str, Any]) -> IQLConfig:
    """`lmls train --method iql` with these settings."""
    s = settings
    fields = ("steps", "steps_per_epoch", "batch_size", "pca_dim")
    return flat_config(IQLConfig, **_run_fields(dataset, out, s), lr=s["learning_rate"], **{k: s[k] for k in fields})


def build_collect(out: Path, settings: dict[str, Any]) -> CollectConfig:
    """`lmls collect` with these settings."""
    s = settings
    camera = SimCameraConfig(image_size=s["image_size"], tilt=s["tilt"])
    return CollectConfig(task=s["task"], episodes=s["episodes"], out=out, seed=s["seed"], camera=camera, progress=False)


def build_eval(checkpoint: Path, out: Path, settings: dict[str, Any]) -> EvalConfig:
    """`lmls eval` with these settings (no videos)."""
    s = settings
    return EvalConfig(
        checkpoint=checkpoint,
        task=s["task"],
        episodes=s["episodes"],
        split=s["split"],
        goal=s["goal"],
        max_steps=s["max_steps"],
        workers=s["workers"],
        trace=s["trace"],
        out=out,
        videos=0,
        progress=False,
    )


def run_lmls(dataset: Path, out: Path, settings: dict[str, Any]) -> Path:
    train(build_lmls(dataset, out, settings))
    return out


def run_bc(dataset: Path, out: Path, settings: dict[str, Any]) -> Path:
    train_policy(build_bc(dataset, out, settings))
    return out


def run_ibc(dataset: Path, out: Path, settings: dict[str, Any]) -> Path:
    train_policy(build_ibc(dataset, out, settings))
    return out


def run_iql(dataset: Path, out: Path, settings: dict[str, Any]) -> Path:
    # The fixture was recorded by seeding torch with the run's seed right before train_iql, as every method's
    # TrainingRun now does itself before building the (random) trunk.
    train_iql(build_iql(dataset, out, settings))
    return out


TRAINING_CASES = {
    "lmls_frozen": (run_lmls, LMLS_FROZEN),
    "lmls_gripper_subset": (run_lmls, LMLS_GRIPPER_SUBSET),
    "bc": (run_bc, BC),
    "ibc": (run_ibc, IBC),
    "iql": (run_iql, IQL),
}
EVAL_CASES = {"eval_lmls": (run_lmls, EVAL_LMLS_TRAIN), "eval_bc": (run_bc, EVAL_BC_TRAIN)}

# --- what a run leaves behind, as comparable records -------------------------------------------------------


def machine_fingerprint() -> dict[str, Any]:
    """What decides whether floating-point results can be bit-identical to the fixture's."""
    model, flags = "", []
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and not model:
                model = value.strip()
            if key.strip() == "flags" and not flags:
                simd = ("sse", "avx", "fma", "f16c", "amx")
                flags = sorted(f for f in value.split() if f.startswith(simd))
    return {
        "cpu": model or platform.processor(),
        "processor": platform.processor(),
        "machine": platform.machine(),
        "cpu_flags": flags,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "numpy": np.__version__,
        "mujoco": importlib.metadata.version("mujoco"),
    }


def _plain_number(value: float) -> float | str:
    """JSON-safe: non-finite floats as strings (the fixture stays standard JSON)."""
    return value if math.isfinite(value) else str(value)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, float):
        return _plain_number(value)
    return value


def tensor_records(path: Path) -> dict[str, dict[str, Any]]:
    """Every tensor of a model.safetensors: dtype, shape, sha256 of its bytes, float64 sum and sum of squares."""
    records = {}
    for name, tensor in sorted(load_file(path).items()):
        flat = tensor.contiguous().reshape(-1)
        as_double = flat.double()
        records[name] = {
            "dtype": str(tensor.dtype).removeprefix("torch."),
            "shape": list(tensor.shape),
            "sha256": hashlib.sha256(flat.view(torch.uint8).numpy().tobytes()).hexdigest(),
            "sum": float(as_double.sum()),
            "sumsq": float((as_double * as_double).sum()),
        }
    return records


def _timing(key: str) -> bool:
    """Wall-clock metrics (train/epoch_seconds; d3rlpy's time_* entries), which no rerun repeats."""
    name = key.rsplit("/", 1)[-1]
    return "seconds" in name or name.startswith("time")


def _significant(value: Any) -> Any:
    if isinstance(value, float) and math.isfinite(value):
        return float(f"{value:.6g}")
    return _plain(value)


def run_record(run: Path) -> dict[str, Any]:
    """A run's checkpoints (last, and best where it exists) and the last line of its metrics.jsonl."""
    checkpoints = {}
    for name in ("last", "best"):
        folder = run / "checkpoints" / name
        if folder.is_dir():
            saved = json.loads((folder / "config.json").read_text())
            checkpoints[name] = {
                "epoch": saved["epoch"],
                "model": _plain(saved["model"]),
                "tensors": tensor_records(folder / "model.safetensors"),
            }
    last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    metrics = {k: _significant(v) for k, v in sorted(last.items()) if not _timing(k)}
    return {"checkpoints": checkpoints, "metrics": metrics}


EVAL_DROPPED = (
    "command",
    "lmls_version",
    "created",
    "argv",
    "config_type",
    "config",
    "seconds",
    "video_paths",
    "checkpoint_digest",
)
"""eval_info.json's entries left out: the config record (time, argv, paths, the echoed settings), wall time, the
videos' paths and the checkpoint files' digest (their config.json holds the run's times and paths)."""
EVAL_TIMES = ("eval_s", "eval_ep_s")
"""The wall times in eval_info.json's LeRobot-shaped `aggregated`, left out too."""


def eval_record(out: Path) -> dict[str, Any]:
    """The deterministic part of eval_info.json: the summary and every episode's record and per-step trace."""
    info = json.loads((out / "eval_info.json").read_text())
    summary = {k: v for k, v in info.items() if k not in EVAL_DROPPED and k != "records"}
    summary["aggregated"] = {k: v for k, v in summary["aggregated"].items() if k not in EVAL_TIMES}
    records = [{k: v for k, v in r.items() if k != "seconds"} for r in info["records"]]
    return _plain({**summary, "records": records})


# --- comparison ------------------------------------------------------------------------------------------------


NEWER_THAN_FIXTURE = frozenset({"sum_reward", "max_reward", "reward", "per_episode", "aggregated", "true_dynamics"})
"""Keys lmls writes that the fixture's machine has not recorded yet (the episodes' Meta-World rewards, the
LeRobot-shaped summary of them, the --true-dynamics setting): where the fixture lacks them they are not
compared, and regenerating the fixture on its machine records them. Values computed on another machine cannot be
added by hand: they would differ from that machine's in the last bits, which its bit-exact check compares."""


def _close(actual: float, expected: float, rtol: float, atol: float) -> bool:
    return math.isclose(actual, expected, rel_tol=rtol, abs_tol=atol)


def differences(actual: Any, expected: Any, exact: bool, where: str = "") -> list[str]:
    """Where `actual` departs from `expected`: equality when `exact`, else numbers to rtol 1e-3 / atol 1e-4."""
    if isinstance(expected, dict) and isinstance(actual, dict):
        if "sha256" in expected and "sumsq" in expected:
            return _tensor_differences(actual, expected, exact, where)
        out = []
        for key in sorted(expected.keys() - actual.keys()):
            out.append(f"{where}/{key}: missing (expected {expected[key]!r:.80})")
        for key in sorted(actual.keys() - expected.keys() - NEWER_THAN_FIXTURE):
            out.append(f"{where}/{key}: not in the fixture (got {actual[key]!r:.80})")
        for key in sorted(expected.keys() & actual.keys()):
            out += differences(actual[key], expected[key], exact, f"{where}/{key}")
        return out
    if isinstance(expected, list) and isinstance(actual, list):
        if len(actual) != len(expected):
            return [f"{where}: {len(actual)} items, expected {len(expected)}"]
        return [
            d
            for k, (a, e) in enumerate(zip(actual, expected, strict=True))
            for d in differences(a, e, exact, f"{where}[{k}]")
        ]
    numbers = (int, float)
    if (
        not exact
        and isinstance(actual, numbers)
        and isinstance(expected, numbers)
        and not isinstance(actual, bool)
        and not isinstance(expected, bool)
    ):
        if _close(float(actual), float(expected), VALUE_RTOL, VALUE_ATOL):
            return []
        return [f"{where}: {actual!r}, expected {expected!r} (beyond rtol {VALUE_RTOL}, atol {VALUE_ATOL})"]
    if actual == expected and type(actual) is type(expected):
        return []
    return [f"{where}: {actual!r:.120}, expected {expected!r:.120}"]


def _tensor_differences(actual: dict, expected: dict, exact: bool, where: str) -> list[str]:
    out = [
        f"{where}: {key} {actual[key]}, expected {expected[key]}"
        for key in ("dtype", "shape")
        if actual[key] != expected[key]
    ]
    if out:
        return out
    if exact:
        if actual["sha256"] != expected["sha256"]:
            out.append(
                f"{where}: bytes differ (sha256 {actual['sha256'][:12]} vs {expected['sha256'][:12]}; "
                f"sum {actual['sum']!r} vs {expected['sum']!r}, sumsq {actual['sumsq']!r} vs {expected['sumsq']!r})"
            )
        return out
    norm = math.sqrt(max(expected["sumsq"], 0.0))
    if not _close(actual["sum"], expected["sum"], TENSOR_RTOL, TENSOR_RTOL * norm):
        out.append(f"{where}: sum {actual['sum']!r}, expected {expected['sum']!r} (beyond rtol {TENSOR_RTOL})")
    if not _close(actual["sumsq"], expected["sumsq"], TENSOR_RTOL, 1e-12):
        out.append(f"{where}: sumsq {actual['sumsq']!r}, expected {expected['sumsq']!r} (beyond rtol {TENSOR_RTOL})")
    return out


def _dumps(value: Any, indent: str = "") -> str:
    """Indented JSON with every part that fits in 120 characters on one line (one line per tensor)."""
    flat = json.dumps(value, allow_nan=False)
    if len(indent) + len(flat) <= 120 or not isinstance(value, dict | list) or not value:
        return flat
    inner = indent + " "
    if isinstance(value, dict):
        parts = [f"{inner}{json.dumps(k)}: {_dumps(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(parts) + "\n" + indent + "}"
    return "[\n" + ",\n".join(inner + _dumps(v, inner) for v in value) + "\n" + indent + "]"


DISCRETE_METRICS = ("top1", "accuracy")
"""Metrics that count argmax or threshold decisions: near-ties flip them between CPUs (IBC's top1 moved from
0.113 to 0.071 with one thread instead of two, its weights agreeing to 4e-7), so only equal fingerprints
compare them."""


def _tolerant_view(record: dict[str, Any]) -> dict[str, Any]:
    """What another machine is compared on: not the input dataset's bytes (its encoded videos and simulated
    states may differ there), nor the discrete metrics."""
    view = {k: v for k, v in record.items() if k != "dataset"}
    view["metrics"] = {
        k: v for k, v in record["metrics"].items() if not k.rsplit("/", 1)[-1].endswith(DISCRETE_METRICS)
    }
    return view


def nearest_machine(
    machines: list[dict[str, Any]], fingerprint: dict[str, Any], case: str | None = None
) -> dict[str, Any] | None:
    """The fixture's record for this fingerprint, else the first with the same vector capability, else the first;
    with `case`, among the records that hold that case."""
    machines = [m for m in machines if case is None or case in m["cases"]]
    for wanted in (
        lambda m: m["fingerprint"] == fingerprint,
        lambda m: m["fingerprint"].get("torch_cpu_capability") == fingerprint.get("torch_cpu_capability"),
        lambda m: True,
    ):
        for machine in machines:
            if wanted(machine):
                return machine
    return None


def stored_machines(stored: dict[str, Any]) -> list[dict[str, Any]]:
    """The fixture's per-machine records (a file of one machine, {"fingerprint", "cases"}, is one record)."""
    return stored["machines"] if "machines" in stored else [stored] if stored.get("fingerprint") else []


class Golden:
    """The fixture: compares a case with its record, or (LMLS_UPDATE_PARITY=1 or add) collects it to rewrite the
    file."""

    def __init__(self) -> None:
        self.fingerprint = machine_fingerprint()
        self.machines = stored_machines(json.loads(FIXTURE.read_text()) if FIXTURE.is_file() else {})
        self.new: dict[str, Any] = {}

    def check(self, name: str, settings: dict[str, Any], record: dict[str, Any]) -> None:
        record = {"settings": _plain(settings), **record}
        if UPDATE:
            self.new[name] = record
            return
        stored = nearest_machine(self.machines, self.fingerprint, name)
        if stored is None:
            pytest.fail(f"{FIXTURE} has no case {name!r}; record it with LMLS_UPDATE_PARITY=1 (see the docstring)")
        rounded = name in stored.get("rounding_changed", [])
        self.stored, self.exact = stored, stored["fingerprint"] == self.fingerprint and not rounded
        expected = stored["cases"][name]
        assert record["settings"] == expected["settings"], (
            f"{name}: the case's settings are not the fixture's; a new API changes the builder functions, "
            "not the settings (or regenerate the fixture, if results are meant to change)"
        )
        if not self.exact:
            record, expected = _tolerant_view(record), _tolerant_view(expected)
        found = differences(record, expected, self.exact, name)
        if self.exact:
            how = "same machine fingerprint as the fixture's, so bit-identical tensors and equal records are required"
        elif rounded:
            how = (
                "a record made before a change of floating-point rounding in this case (its `rounding_changed`), "
                f"so only tensor sums and sums of squares to rtol {TENSOR_RTOL} and other numbers to rtol "
                f"{VALUE_RTOL} / atol {VALUE_ATOL} are checked; record it again here with LMLS_UPDATE_PARITY=add"
            )
        else:
            changed = {
                k: (self.fingerprint.get(k), self.stored["fingerprint"].get(k))
                for k in self.fingerprint.keys() | self.stored["fingerprint"].keys()
                if self.fingerprint.get(k) != self.stored["fingerprint"].get(k)
            }
            how = (
                f"another machine than the nearest of the fixture's ({changed}; this machine's value first), so "
                f"only tensor sums and sums of squares to rtol {TENSOR_RTOL} and other numbers to rtol "
                f"{VALUE_RTOL} / atol {VALUE_ATOL} are checked"
            )
        assert not found, (
            f"{name} differs from {FIXTURE.name} ({how}):\n"
            + "\n".join(found[:40])
            + (f"\n... and {len(found) - 40} more" if len(found) > 40 else "")
        )

    def write(self) -> None:
        """This machine's record (its cases not rerun kept), after the others' with `add`, else alone."""
        mine = next((m for m in self.machines if m["fingerprint"] == self.fingerprint), None)
        cases = {**(mine["cases"] if mine else {}), **self.new}
        others = [m for m in self.machines if m is not mine] if ADD_MACHINE else []
        record: dict[str, Any] = {"fingerprint": self.fingerprint, "cases": dict(sorted(cases.items()))}
        if rounded := [c for c in (mine or {}).get("rounding_changed", []) if c not in self.new]:
            record["rounding_changed"] = rounded
        machines = [*others, record]
        FIXTURE.parent.mkdir(parents=True, exist_ok=True)
        FIXTURE.write_text(_dumps({"machines": machines}) + "\n")


@pytest.fixture(scope="module")
def golden() -> Iterator[Golden]:
    store = Golden()
    yield store
    if UPDATE and store.new:
        store.write()


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six short episodes of different lengths, with the simulator state IQL's rewards need."""
    root = tmp_path_factory.mktemp("parity") / "ds"
    return write_dataset(root, [sim_like_episode(12 + 2 * (k % 3), k, reach_at=5, solved_at=10) for k in range(6)])


@pytest.fixture(scope="module")
def push_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two real Meta-World push-correct demonstrations at 32 px, the camera tilted as the paper's push."""
    out = tmp_path_factory.mktemp("parity-push") / "push"
    collect(build_collect(out, PUSH_COLLECT))
    return out


# --- the tests -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(TRAINING_CASES))
def test_training_reproduces_the_golden_checkpoints(
    name: str, tiny_dataset: Path, tmp_path: Path, golden: Golden
) -> None:
    """With fixed seeds, each method's checkpoints (last and best) and last metrics are the recorded ones."""
    run, settings = TRAINING_CASES[name]
    run_dir = run(tiny_dataset, tmp_path / "run", settings)
    golden.check(name, settings, {"dataset": digest(tiny_dataset), **run_record(run_dir)})


@pytest.mark.parametrize("name", sorted(EVAL_CASES))
def test_lmls_eval_reproduces_the_golden_records(name: str, push_dataset: Path, tmp_path: Path, golden: Golden) -> None:
    """A run trained on real push-correct demonstrations is the recorded one, and so is its closed-loop
    evaluation: every episode's outcome and every step's controller numbers, motion and positions."""
    run, settings = EVAL_CASES[name]
    run_dir = run(push_dataset, tmp_path / "run", settings)
    evaluate(build_eval(run_dir, tmp_path / "eval", EVAL))
    record = {"dataset": digest(push_dataset), **run_record(run_dir), "eval": eval_record(tmp_path / "eval")}
    golden.check(name, {"collect": PUSH_COLLECT, "train": settings, "eval": EVAL}, record)


def test_each_machine_is_compared_with_its_own_record_or_the_nearest() -> None:
    avx512 = {"cpu": "A", "torch_cpu_capability": "AVX512", "torch_threads": 2}
    avx2 = {"cpu": "A", "torch_cpu_capability": "AVX2", "torch_threads": 2}
    machines = [{"fingerprint": avx512, "cases": {"x": 1}}, {"fingerprint": avx2, "cases": {"x": 2}}]
    assert nearest_machine(machines, avx2)["cases"] == {"x": 2}
    assert nearest_machine(machines, avx512 | {"torch_threads": 1})["cases"] == {"x": 1}  # not exact: tolerant
    assert nearest_machine(machines, avx2 | {"cpu": "B"})["cases"] == {"x": 2}  # the same kernels
    assert nearest_machine(machines, {"torch_cpu_capability": "DEFAULT"})["cases"] == {"x": 1}  # the first
    assert nearest_machine([], avx2) is None
    partial = [{"fingerprint": avx512, "cases": {"x": 1}}, {"fingerprint": avx2, "cases": {"x": 2, "y": 3}}]
    assert nearest_machine(partial, avx512, "y")["cases"]["y"] == 3  # a case only another machine holds
    assert nearest_machine(partial, avx512, "z") is None
    one = {"fingerprint": avx2, "cases": {"x": 3}}  # a file of one machine
    assert stored_machines(one) == [one] and stored_machines({"machines": machines}) == machines
    assert stored_machines({}) == []


def test_a_case_whose_rounding_changed_is_compared_tolerantly_on_its_own_machine(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(sys.modules[__name__], "UPDATE", False)  # compares even while the fixture is re-recorded
    golden = Golden()
    tensor = {"dtype": "float32", "shape": [2], "sha256": "a" * 64, "sum": 1.0, "sumsq": 0.5}
    stored = {"settings": {}, "checkpoints": {"last": {"tensors": {"w": tensor}}}, "metrics": {"loss": 0.5}}
    golden.machines = [{"fingerprint": golden.fingerprint, "cases": {"x": stored, "y": stored}}]

    def record(total: float) -> dict[str, Any]:
        return {
            "checkpoints": {"last": {"tensors": {"w": tensor | {"sha256": "b" * 64, "sum": total}}}},
            "metrics": {"loss": 0.5},
        }

    near = record(1.0 + 1e-6)
    with pytest.raises(AssertionError, match="bit-identical"):
        golden.check("x", {}, near)  # the record's own fingerprint: exact
    golden.machines[0]["rounding_changed"] = ["x"]
    golden.check("x", {}, near)  # rounding only: within the tolerances
    far = record(1.1)
    with pytest.raises(AssertionError, match="rounding_changed"):
        golden.check("x", {}, far)
    with pytest.raises(AssertionError, match="bit-identical"):
        golden.check("y", {}, near)  # a case not listed stays exact
    monkeypatch.setattr(sys.modules[__name__], "FIXTURE", tmp_path / "parity.json")
    monkeypatch.setattr(sys.modules[__name__], "ADD_MACHINE", True)
    golden.new = {"x": stored}  # `add` records x again here: the list drops it
    golden.write()
    assert "rounding_changed" not in json.loads((tmp_path / "parity.json").read_text())["machines"][0]
