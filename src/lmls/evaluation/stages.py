"""The cached, resumable stages of an experiment: collect -> pretrain -> train -> evaluate.

`lmls bench` and `lmls demo` run these. Each stage writes into a folder it is
given and skips its work when the folder already holds it:

- collect: a dataset collected with the same settings (its meta/lmls_config.json says so) is kept;
- pretrain: a folder with its trunk.safetensors is kept;
- train: a run whose newest checkpoint reached the config's epochs is kept, an unfinished one resumes (one
  written before runs recorded `gripper_constant` is trained again where its training frames hold one gripper
  state, the case in which a run trained today would differ);
- evaluate: a folder whose eval_info.json was made with the same settings, of the checkpoint that is at its
  path now (`checkpoint_digest`), is kept.

So an interrupted experiment repeats only what is missing. Each stage holds a lock beside its folder
(`.NAME.lock`) while it checks and makes it, so processes sharing a stage (the jobs of `lmls bench --launcher
submitit`, or two invocations at once) make it once: the others wait, then find it made.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from contextlib import AbstractContextManager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from lmls.config_io import config_to_dict, differing_settings
from lmls.file_lock import locked
from lmls.methods import METHODS

if TYPE_CHECKING:
    from collections.abc import Callable

    from lmls.evaluation.config import EvalConfig
    from lmls.sources.collect import CollectConfig
    from lmls.training.config import PretrainConfig

__all__ = ["collect_stage", "collected_as", "evaluate_stage", "pretrain_stage", "stage_lock", "train_stage"]

log = logging.getLogger(__name__)

_HOW = ("out", "progress", "overwrite", "workers")
"""CollectConfig fields that say where and how a collection reports, not what it collects."""


def collected_as(dataset: Path, wanted: CollectConfig) -> bool:
    """Whether `dataset` holds demonstrations collected with `wanted`'s settings (how it reported aside)."""
    from lmls.sources.collect import CollectConfig

    saved = dataset / "meta" / "lmls_config.json"
    if not (dataset / "meta" / "info.json").is_file() or not saved.is_file():
        return False
    have = json.loads(saved.read_text())["config"]
    return not differing_settings(have, config_to_dict(wanted), config_to_dict(CollectConfig()), _HOW)


def stage_lock(folder: Path) -> AbstractContextManager[None]:
    """The lock a stage holds while it checks and makes `folder` (a hidden file beside it)."""
    folder = Path(folder)
    return locked(folder.parent / f".{folder.name}.lock", waiting=f"{folder}: another process is making it; waiting")


def collect_stage(config: CollectConfig) -> Path:
    """The dataset `config` describes, collected into config.out unless it is there already."""
    from lmls.sources.collect import collect

    with stage_lock(config.out):
        if not collected_as(config.out, config):
            if (config.out / "meta" / "info.json").is_file():
                log.warning("%s: collected with other settings; collecting again", config.out)
            collect(config)
    return config.out


def pretrain_stage(config: PretrainConfig) -> Path:
    """The trunk `config` pre-trains (its out/trunk.safetensors), made unless it is there already."""
    from lmls.training.pretrain import pretrain

    trunk = config.out / "trunk.safetensors"
    with stage_lock(config.out):
        if not trunk.is_file():
            pretrain(config)
    return trunk


def train_stage(config: Any, checkpoint: Literal["best", "last"] = "best") -> tuple[Path, int]:
    """Trains (or resumes, or reuses) the run `config` describes.

    Returns the checkpoint to evaluate and the epoch the run had reached before this call: 0 for a fresh run, an
    earlier invocation's last epoch for a resumed or finished one. The checkpoint is checkpoints/best where
    `checkpoint` is best and the run keeps one, else checkpoints/last (the newest epoch)."""
    from lmls.models.checkpoint import last_checkpoint

    out = config.run.folder(config.method)
    with stage_lock(out):
        last = last_checkpoint(out) / "config.json"
        if last.is_file() and _predates_gripper_rule(json.loads(last.read_text()), config.run):
            log.warning(
                "%s: trained before lmls recorded whether its demonstrations hold the gripper in one state "
                "(gripper_constant); training it again",
                out,
            )
            shutil.rmtree(out)
        reached = int(json.loads(last.read_text())["epoch"]) if last.is_file() else 0
        epochs = config.optim.epochs if hasattr(config, "optim") else config.epochs  # IQL: epochs of steps_per_epoch
        if reached < epochs:
            METHODS.get(config.method).train(config)
    best = out / "checkpoints" / "best"
    return (best if checkpoint == "best" and (best / "config.json").is_file() else last_checkpoint(out)), reached


def _predates_gripper_rule(saved: dict, run: Any) -> bool:
    """Whether a checkpoint's config was written before runs recorded `gripper_constant` and its controllers
    would let G decide a gripper that a run trained today holds (`lmls.control.gripper_rule`).

    `run` is the RunConfig the checkpoint was trained with. Where its training frames carry both gripper
    states, a run trained today records None and lets G decide too, so the checkpoint is as good as new; where
    they hold one state, or the dataset cannot be read to say, it predates the rule."""
    if not bool(saved.get("gripper_trained", True)) or "gripper_constant" in saved:
        return False
    from lmls.data.dataset import EpisodeDataset
    from lmls.data.transitions import split_episodes
    from lmls.errors import DatasetError
    from lmls.training.run import gripper_constant

    try:
        ds = EpisodeDataset(run.dataset, stride=run.stride, progress=False)
    except (DatasetError, OSError):
        return True
    train_episodes, _ = split_episodes(ds.num_episodes, run.val_fraction, run.seed)
    return gripper_constant(ds, train_episodes, run.seed, run.gripper_delay) is not None


def evaluate_stage(config: EvalConfig, rerun_if: Callable[[dict], bool] | None = None) -> dict:
    """The evaluation `config` describes (its eval_info.json, with eval_dir added), run unless config.out holds
    one made with the same settings (how it ran aside) for which `rerun_if` (given its eval_info) is not true."""
    from lmls.control.loading import checkpoint_method
    from lmls.evaluation.config import EvalConfig
    from lmls.evaluation.rollout import evaluate

    if config.out is None:
        raise ValueError("evaluate_stage needs an EvalConfig with out set")
    # eval_info.json records the controller it ran, the checkpoint's own method where none was named
    config = dataclasses.replace(config, controller=config.controller or checkpoint_method(config.checkpoint))
    saved = config.out / "eval_info.json"
    if saved.is_file():
        info = json.loads(saved.read_text())
        have = info.get("config", {})
        defaults = config_to_dict(EvalConfig(checkpoint=config.checkpoint))
        stale = rerun_if is not None and rerun_if(info)
        checkpoint = Path(config.checkpoint)
        if _checkpoint_changed(info, saved, checkpoint):
            log.warning("%s: its checkpoint %s was written again since; evaluating again", config.out, checkpoint)
            stale = True
        if stale or differing_settings(have, config_to_dict(config), defaults, ("progress", "workers", "out")):
            shutil.rmtree(config.out)
    if not saved.is_file():
        evaluate(config)
    return json.loads(saved.read_text()) | {"eval_dir": str(config.out)}


def _checkpoint_changed(info: dict, saved: Path, checkpoint: Path) -> bool:
    """Whether the checkpoint an evaluation ran is no longer the file at its path: its recorded
    `checkpoint_digest` differs, or, for evaluations that predate the digest, the checkpoint's config.json is
    newer than the evaluation's eval_info.json."""
    from lmls.models.checkpoint import checkpoint_digest, resolve_checkpoint

    if "checkpoint_digest" in info:
        return info["checkpoint_digest"] != checkpoint_digest(checkpoint)
    return (resolve_checkpoint(checkpoint) / "config.json").stat().st_mtime > saved.stat().st_mtime
