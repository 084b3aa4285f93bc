"""`lmls demo`: the whole method on a fresh machine, with no downloads, and a report.

collect push demonstrations (Meta-World's push-v3, from an expert that corrects a
small miss at the puck: task push-correct) -> train LMLS -> evaluate it and the random-action
baseline on the same test starts with independent goal images -> report.md
with success rates (success_end: the task solved at the episode's end) and 95%
Wilson intervals, loss curves (PNG) and a rollout video. Each stage is skipped
when its output already exists, so a rerun only repeats what is missing; a
dataset collected with other settings (--demos, --tilt, ...) is collected again
and the run trained on it is discarded.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from lmls.atomic import replaced, write_text
from lmls.config_io import config_to_dict, differing_settings
from lmls.control.config import PlannerConfig
from lmls.data.config import AugmentConfig
from lmls.envs.metaworld_tasks import TASKS
from lmls.envs.sim_camera import SimCameraConfig
from lmls.envs.starts import Split
from lmls.evaluation.config import EvalConfig, check_protocol
from lmls.evaluation.goal_images import GoalImage
from lmls.machine import describe
from lmls.methods import METHODS
from lmls.training.config import LMLSConfig, RunConfig
from lmls.training.presets import CPU_EPOCHS, apply_preset

__all__ = ["DemoConfig", "run_demo"]

log = logging.getLogger(__name__)


@dataclass
class DemoConfig:
    """Collect, train, evaluate and report on push, on this machine's CPU."""

    out: Path = Path("runs/demo")
    """Folder for the dataset, the run, the evaluations and report.md."""
    task: str = "push-correct"
    """Simulated task. push-correct is Meta-World's push with an expert that arrives beside the puck and
    slides onto it; `--task push` uses Meta-World's own expert (docs/LEARNING.md compares them)."""
    demos: int = 100
    """Demonstrations to collect (the paper's push: 100)."""
    action_noise: float = 0.0
    """Std of Gaussian noise on the expert's commands during collection, Meta-World units (1 = 1 cm per step)."""
    image_size: int = 128
    """Wrist-camera resolution, pixels."""
    tilt: float = 15.0
    """Wrist camera pitched this many degrees forward of Meta-World's almost straight-down view, degrees (a
    carried puck's goal then stays in view; docs/LEARNING.md measures 0, 15 and 30)."""
    epochs: int = CPU_EPOCHS
    """Training epochs; the rest of training is the `cpu` preset (frozen trunk, cached features)."""
    views: int = RunConfig.views
    """Random augmented views of each frame whose trunk features are cached for training (the `cpu` preset: 4);
    each costs one trunk pass per frame."""
    episodes: int = 20
    """Evaluation episodes per controller."""
    max_steps: int = 150
    """Controller steps per evaluation episode (the expert needs about 60)."""
    seed: int = 0
    """Seed of collection and training (evaluation starts are the split's: val 1000, test 2000)."""
    split: Split = Split.TEST
    """Evaluation starts: test (to report) or val (to tune on)."""
    goal: GoalImage = GoalImage.INDEPENDENT
    """Goal images: independent (a second, noisy demonstration's end view), replica or perturbed."""
    workers: int = 2
    """Processes that simulate episodes in parallel, in the collection and in each evaluation (the data and
    results equal a serial run's)."""
    progress: bool = True
    """Show progress bars."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    """Planner settings."""

    def __post_init__(self) -> None:
        self.split, self.goal, _ = check_protocol(self.split, self.goal)


def _plot_losses(metrics: Path, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in metrics.read_text().splitlines()]
    epochs = [r["epoch"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for ax, key in zip(axes, ("loss_distance", "loss_dynamics", "top1"), strict=True):
        for split in ("train", "val"):
            values = [r.get(f"{split}/{key}") for r in rows]
            if any(v is not None for v in values):
                ax.plot(epochs, values, label=split)
        ax.set_title(key)
        ax.set_xlabel("epoch")
        ax.legend()
    fig.tight_layout()
    with replaced(out) as partial:
        fig.savefig(partial, dpi=80)
    plt.close(fig)
    return out


def run_demo(config: DemoConfig) -> Path:
    """Runs (or completes) the demo; returns the report's path."""
    from lmls.evaluation.stages import collect_stage, collected_as, evaluate_stage, train_stage
    from lmls.models.checkpoint import last_checkpoint
    from lmls.sources.collect import CollectConfig

    started = time.perf_counter()
    out = Path(config.out)
    dataset, run = out / f"{config.task}-demos", out / "run"
    wanted = CollectConfig(
        task=config.task,
        episodes=config.demos,
        out=dataset,
        seed=config.seed,
        action_noise=config.action_noise,
        camera=SimCameraConfig(image_size=config.image_size, tilt=config.tilt),
        workers=config.workers,
        progress=config.progress,
        overwrite=True,
    )
    stages: dict[str, float] = {}  # this invocation's seconds per stage (a stage whose output exists is ~0)
    if not collected_as(dataset, wanted):
        if (dataset / "meta" / "info.json").is_file():
            log.warning("%s: collected with other settings; collecting again and retraining %s", dataset, run)
        shutil.rmtree(run, ignore_errors=True)  # a run (and its evaluations) trained on other demonstrations
        collect_stage(wanted)
    stages["collect"] = time.perf_counter() - started
    preset = apply_preset(LMLSConfig(run=RunConfig(dataset=dataset)), "cpu")
    train_config = dataclasses.replace(
        preset,
        run=dataclasses.replace(
            preset.run,
            out=run,
            seed=config.seed,
            progress=config.progress,
            save_every=config.epochs,
            views=config.views,
            augment=AugmentConfig(input_size=config.image_size),
        ),
        optim=dataclasses.replace(preset.optim, epochs=config.epochs),
    )
    changed = _changed_training(run, train_config)
    if changed:
        log.warning("%s: trained with other settings (%s); training again", run, changed)
        shutil.rmtree(run)
    before = _epoch_seconds(run / "metrics.jsonl")
    stage_started = time.perf_counter()
    checkpoint, _ = train_stage(train_config)
    stages["train"] = time.perf_counter() - stage_started
    stages["train epochs"] = _epoch_seconds(run / "metrics.jsonl") - before  # the rest: trunk features, start-up
    results = {}
    for method in ("lmls", "random"):  # the trained model, and random actions on the same starts
        stage_started = time.perf_counter()
        results[method] = evaluate_stage(
            EvalConfig(
                checkpoint=checkpoint,
                out=run / f"eval-{config.task}-{method}",
                workers=config.workers,
                task=config.task,
                episodes=config.episodes,
                max_steps=config.max_steps,
                split=config.split,
                goal=config.goal,
                controller=METHODS.get(method).controller,
                videos=2 if method == "lmls" else 0,
                progress=config.progress,
                planner=config.planner,
            )
        )
        stages[f"evaluate {method}"] = time.perf_counter() - stage_started
    curves = _plot_losses(run / "metrics.jsonl", out / "losses.png")
    grid = train_config.run.encoder.pool_grid
    pooling = "global average pool" if grid == 1 else f"{grid} x {grid} pooled"
    epoch = json.loads((checkpoint / "config.json").read_text())["epoch"]  # the evaluated checkpoint's
    seconds = time.perf_counter() - started
    lines = [
        f"# lmls demo: {config.task}",
        "",
        f"Task: {TASKS.get(config.task).description} (`{config.task}`).",
        "",
        f"{config.demos} scripted demonstrations at {config.image_size} px (action noise {config.action_noise}, "
        f"wrist camera pitched {config.tilt:g} degrees forward), "
        f"frozen random-init ResNet-18 trunk ({pooling}; its features cached for the centre view and "
        f"{config.views} augmented view{'s' if config.views > 1 else ''} of each frame), "
        f"{config.epochs} epochs of head + dynamics, "
        f"checkpoint `{checkpoint.name}` (epoch {epoch}, lowest validation InfoNCE), "
        f"{config.episodes} evaluation episodes per controller on the same {config.split.value} starts with "
        f"{config.goal.value} goal images, actions executed by the servo (camera driven to each target pose). "
        "success_end: the task solved at the episode's last step; success_any: at any step.",
        "",
        "| controller | success_end | rate | 95% CI (Wilson) | success_any |",
        "|---|---|---|---|---|",
    ]
    for name, result in results.items():
        low, high = result["ci95"]
        lines.append(
            f"| {name} | {result['successes']}/{result['episodes']} | {100 * result['success_rate']:.0f}% | "
            f"{100 * low:.0f}-{100 * high:.0f}% | {result['successes_any']}/{result['episodes']} |"
        )
    last = json.loads((last_checkpoint(run) / "config.json").read_text())
    val = {k: round(v, 3) for k, v in last["metrics"].items() if k.startswith("val/")}
    lines += [
        "",
        f"Final validation metrics: {val}",
        "",
        f"![losses]({curves.name})",
        "",
        f"Rollout videos (observation | goal): `{Path(results['lmls']['eval_dir']).relative_to(out)}/rollout-000.mp4`",
        "",
        f"Wall time: {seconds:.0f} s on this machine ({_stage_summary(stages)}; `timings.json`).",
    ]
    write_text(
        out / "timings.json", json.dumps({"seconds": seconds, "stages": stages, "machine": describe()}, indent=2)
    )
    report = out / "report.md"
    write_text(report, "\n".join(lines) + "\n")
    return report


def _changed_training(run: Path, config: LMLSConfig) -> str:
    """The settings the run in `run` was started with that differ from `config`'s ("" when none, or no run), as
    the trainer compares them before resuming (`lmls.training.run.OPERATIONAL` may differ); and a run that went
    past `config`'s epochs, whose best checkpoint could come from a later epoch."""
    from lmls.models.checkpoint import last_checkpoint
    from lmls.training.run import OPERATIONAL

    saved = last_checkpoint(run) / "config.json"
    if not saved.is_file():
        return ""
    record = json.loads(saved.read_text())
    new = config_to_dict(config)
    differ = [f"{name} {a} -> {b}" for name, a, b in differing_settings(record["config"], new, new, OPERATIONAL)]
    if int(record["epoch"]) > config.optim.epochs:
        differ.append(f"{record['epoch']} epochs trained, {config.optim.epochs} asked")
    return ", ".join(differ)


def _epoch_seconds(metrics: Path) -> float:
    """Seconds of the training epochs a run's metrics record."""
    rows = map(json.loads, metrics.read_text().splitlines()) if metrics.is_file() else []
    return sum(row.get("train/epoch_seconds", 0.0) for row in rows)


def _stage_summary(stages: dict[str, float]) -> str:
    epochs = stages["train epochs"]
    return (
        f"collection {stages['collect']:.0f} s, training {stages['train']:.0f} s "
        f"(trunk features and start-up {stages['train'] - epochs:.0f} s, epochs {epochs:.0f} s), "
        f"evaluation {stages['evaluate lmls']:.0f} s (LMLS) and {stages['evaluate random']:.0f} s (random)"
    )
