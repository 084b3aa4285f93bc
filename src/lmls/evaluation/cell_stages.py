"""The stages of one bench cell, each in a folder of `--work` named by what it holds, so a new setting is a new
folder and a finished stage is reused: the cell's dataset, its trunk, the run its method evaluates and the
evaluation. `lmls.evaluation.stages` does the work; this module decides what each stage is given.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

from lmls.evaluation.bench_folder import evaluation_protocol
from lmls.evaluation.suites import PAPER_TASKS, RELATED, Cell
from lmls.methods import METHODS
from lmls.models.config import EncoderConfig, TrunkWeights
from lmls.training.config import AugmentConfig, PretrainConfig, RunConfig
from lmls.training.presets import apply_preset, set_fields

if TYPE_CHECKING:
    from lmls.control.stop_test import StopTest
    from lmls.envs.starts import Split
    from lmls.evaluation.bench import Bench, BenchConfig

__all__ = ["dataset", "digest", "evaluate", "file_digest", "sim_task", "train", "trunk"]


def digest(value: object) -> str:
    return hashlib.sha1(json.dumps(value, sort_keys=True, default=str).encode()).hexdigest()[:8]


def file_digest(path: Path) -> str:
    """The first 16 hex digits of the file's SHA-1: a rebuilt trunk is the same file if these are."""
    return hashlib.sha1(path.read_bytes()).hexdigest()[:16]


def _tilt_tag(config: BenchConfig) -> str:
    return f"-tilt{config.tilt:g}" if config.tilt else ""


def sim_task(config: BenchConfig, task: str) -> str:
    """The registered task a suite's task runs on: the paper's push is --push-task, the others themselves."""
    return config.push_task if task == "push" else task


def dataset(bench: Bench, task: str, demos: int, corrective: bool = True) -> Path:
    """The demonstrations of `task` (collected, or reused when complete); `corrective`: with the bench's
    --approach-offset and --demonstrators (a cell's own data), else the experts' own (a trunk's pre-training
    data)."""
    from lmls.envs.metaworld_tasks import TASKS
    from lmls.envs.sim_camera import SimCameraConfig
    from lmls.evaluation.stages import collect_stage
    from lmls.sources.collect import CollectConfig

    config, size = bench.config, bench.budget.image_size
    task = sim_task(config, task)
    revision = TASKS.get(task).revision
    offset = config.approach_offset if corrective else 0.0
    tag = _tilt_tag(config) + (f"-r{revision}" if revision else "")  # a new revision of the experts: new data
    tag += f"-offset{offset:g}cm" if offset else ""
    demonstrators = config.demonstrators if corrective else "expert"
    tag += "-mixed" if demonstrators == "mixed" else ""
    out = config.work / "data" / f"{task}-{demos}-{size}px{tag}"
    camera = SimCameraConfig(image_size=size, tilt=config.tilt)
    collect = CollectConfig(
        task=task,
        episodes=demos,
        out=out,
        camera=camera,
        approach_offset=offset,
        demonstrators=demonstrators,
        workers=bench.budget.workers,
        overwrite=True,
        progress=config.progress,
    )
    return collect_stage(collect)


def trunk(bench: Bench, cell: Cell) -> tuple[TrunkWeights, Path | None]:
    """The trunk weights of a cell: (kind, local file or None)."""
    from lmls.evaluation.stages import pretrain_stage

    config, budget = bench.config, bench.budget
    if cell.representation == "random":
        return TrunkWeights.RANDOM, None
    if cell.representation == "file":
        return config.weights, config.weights_path
    held_out = {cell.task, RELATED.get(cell.task, cell.task)}
    others = [t for t in PAPER_TASKS if t not in held_out]  # never the cell's own task (or its relative)
    name = "+".join(others) + f"-{budget.pretrain_demos}demos-{budget.pretrain_steps}steps-{budget.image_size}px"
    out = config.work / "trunks" / (name + _tilt_tag(config))
    if not (out / "trunk.safetensors").is_file():
        datasets = [dataset(bench, task, budget.pretrain_demos, corrective=False) for task in others]
        pretrain_stage(
            PretrainConfig(
                datasets=datasets,
                out=out,
                steps=budget.pretrain_steps,
                stride=config.stride,
                progress=config.progress,
                augment=AugmentConfig(input_size=min(128, budget.image_size)),
            )
        )
    return TrunkWeights.LMLS, out / "trunk.safetensors"


def train(bench: Bench, cell: Cell, dataset: Path) -> tuple[Path, int]:
    """Trains the run the cell's method evaluates (or resumes or reuses it): `stages.train_stage`'s result.

    The run's folder is named by its method, seed and a digest of what it is (trunk, augmentation, data and the
    settings its method's budget names), so a new budget is a new run."""
    from lmls.evaluation.stages import train_stage

    config = bench.config
    method = METHODS.get(cell.method).evaluates or cell.method
    entry = METHODS.get(method)
    weights, path = trunk(bench, cell)
    encoder = EncoderConfig(weights=weights, weights_path=path, pool_grid=config.pool_grid)
    augment = AugmentConfig(input_size=min(128, bench.budget.image_size))
    identity = {"dataset": dataset, "stride": config.stride, "seed": cell.seed}
    sizes = {name: bench.setting(field) for name, field in entry.budget.items()}
    budget = {name.rsplit(".", 1)[-1]: value for name, value in sizes.items()}
    settings = {"method": method, "encoder": asdict(encoder), "augment": asdict(augment), **identity, **budget}
    out = config.work / "runs" / f"{dataset.name}-{method}-s{cell.seed}-{digest(settings)}"
    # The cpu preset, the method's own settings (lmls-nodyn's loss), its budget, then the bench's run settings.
    preset = apply_preset(entry.config(run=RunConfig(dataset=dataset)), "cpu")
    run = {f"run.{k}": v for k, v in identity.items()} | {"run.out": out, "run.progress": config.progress}
    run |= {"run.encoder": encoder, "run.augment": augment}
    return train_stage(set_fields(preset, {**entry.overrides, **sizes, **run}), checkpoint=config.checkpoint)


HELD_OUT_FOLDS = 2
"""Folds of the val starts in a --stop-rule val run's held-out estimate (`lmls stop-rule --cross-fit`'s default)."""


def evaluate(bench: Bench, cell: Cell, checkpoint: Path) -> dict:
    """The cell's evaluation (eval_info.json's contents). With --stop-rule val, a method planned with d is first
    evaluated on the val starts without a stop, its stop test chosen there (`lmls.evaluation.stop_rule`), and
    the reported evaluation stops by it; the result's `stop_rule` says what was chosen from what. Its
    val_success_end_with_stop is in-sample (the test was chosen on those starts); val_success_end_held_out is
    the honest val estimate: each half of the starts scored under the test chosen on the other half. Where the
    reported split is val itself, that held-out scoring of the val evaluation is what is reported (no start is
    scored under a test chosen on it); with fewer val starts than folds, the evaluation without a stop."""
    from lmls.control.stop_test import StopTest
    from lmls.envs.starts import Split
    from lmls.evaluation.stop_rule import (
        FAMILIES,
        Evaluation,
        choose_stop,
        cross_fit,
        held_out_evaluation,
        sweep_stop,
    )

    config = bench.config
    if config.stop_rule == "none" or not METHODS.get(cell.method).plans_with_distance:
        return _evaluation(bench, cell, checkpoint, config.split, StopTest())
    val = _evaluation(bench, cell, checkpoint, Split.VAL, StopTest(), traces=True)
    evaluations = [Evaluation(Path(val["eval_dir"]), val["records"])]
    sweep = choose_stop(sweep_stop(evaluations, cell.task, FAMILIES))
    held_out = None
    if len(val["records"]) >= HELD_OUT_FOLDS:
        held_out = cross_fit(evaluations, cell.task, HELD_OUT_FOLDS, FAMILIES)
    if config.split == Split.VAL:
        info = val if held_out is None else held_out_evaluation(val, held_out)
        scored = "without a stop: too few val starts to hold any out" if held_out is None else "held out"
    else:
        info = _evaluation(bench, cell, checkpoint, config.split, sweep.chosen)
        scored = "under the test chosen on the val starts"
    info["stop_rule"] = {
        "rule": "val",
        "reported": scored,
        **sweep.chosen.as_dict(),
        "val_eval_dir": val["eval_dir"],
        "val_success_end_without_stop": sweep.successes[0][0],
        "val_success_end_with_stop": sweep.successes[sweep.best][0],
        "val_episodes": len(val["records"]),
        **(
            {"val_success_end_held_out": held_out["successes"][0], "val_held_out_tests": held_out["chosen_per_fold"]}
            if held_out is not None
            else {}
        ),
        "tests_tried": len(sweep.tests),
    }
    return info


def _evaluation(bench: Bench, cell: Cell, checkpoint: Path, split: Split, stop: StopTest, traces: bool = False) -> dict:
    """One evaluation of the cell's checkpoint (cached under --work/evals); `traces`: one whose records hold the
    per-step distances a stop sweep reads (a cached one made before lmls recorded them is run again)."""
    from lmls.control.config import PlannerConfig
    from lmls.evaluation.config import EvalConfig
    from lmls.evaluation.stages import evaluate_stage

    config, budget = bench.config, bench.budget
    settings = {"episodes": budget.episodes, "max_steps": budget.max_steps, "checkpoint": str(checkpoint)}
    settings |= {"split": split.value, "goal": config.goal.value, "goal_offset": list(config.goal_offset)}
    settings |= {"protocol": evaluation_protocol()}  # evaluations under other lmls eval defaults are not reused
    if not stop.never:
        settings["stop"] = stop.as_dict()  # without one, the cache key is the one evaluations always had
    if config.gripper_patience != 1:
        settings["gripper_patience"] = config.gripper_patience  # likewise
    task = sim_task(config, cell.task)
    name = f"{task}-{cell.demos}-{cell.method}-{cell.representation}-s{cell.seed}-{digest(settings)}"
    return evaluate_stage(
        rerun_if=(lambda info: any("distance_trace" not in r for r in info["records"])) if traces else None,
        config=EvalConfig(
            checkpoint=checkpoint,  # the camera (with its tilt) is the one the checkpoint's data was collected with
            task=task,
            episodes=budget.episodes,
            max_steps=budget.max_steps,
            split=split,
            goal=config.goal,
            goal_offset=config.goal_offset,
            controller=METHODS.get(cell.method).controller,  # None: the checkpoint's own
            out=config.work / "evals" / name,
            videos=1,
            workers=budget.workers,
            progress=config.progress,
            planner=PlannerConfig(
                stop_distance=stop.distance,
                stop_patience=stop.patience,
                stop_rise=stop.rise,
                gripper_patience=config.gripper_patience,
            ),
        ),
    )
