"""Checkpoints: model.safetensors + config.json (+ training state for resume), as LeRobot keeps them.

    <run>/checkpoints/epoch-0050/    one folder per saved epoch, each written atomically
    <run>/checkpoints/last           a relative symlink to the newest epoch folder (a file naming it where the
                                     file system has no symlinks); every epoch is saved, older ones pruned to
                                     the newest few of every save_every-th
    <run>/checkpoints/best/          the epoch with the lowest validation loss (a copy: it outlives pruning)
        model.safetensors   the model's weights and the planner's candidate actions
        config.json         the training config and what the model expects (encoding, sizes)
        training_state.pt   optimizer, sampler, RNG states (tensors and primitives only)

Writing them; reading them is `lmls.models.checkpoint`'s. Every file of a checkpoint has the same permissions
(the process's umask applied to rw for all). Nothing is unpickled beyond `torch.load(weights_only=True)`.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import save_file

from lmls.atomic import written_whole
from lmls.config_io import differing_settings
from lmls.errors import ConfigError
from lmls.models.checkpoint import CANDIDATES_KEY, last_checkpoint, migrate_config

__all__ = [
    "check_resumable",
    "load_training_state",
    "save_checkpoint",
    "save_epoch",
]


def save_checkpoint(
    folder: Path, model: torch.nn.Module, candidates: torch.Tensor, config: dict, training_state: dict | None = None
) -> Path:
    """Writes a checkpoint folder atomically (a temporary sibling, then a rename)."""
    folder = Path(folder)
    with written_whole(folder) as tmp:
        tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        tensors[CANDIDATES_KEY] = candidates.detach().cpu().contiguous().float()
        save_file(tensors, tmp / "model.safetensors")
        (tmp / "config.json").write_text(json.dumps(config, indent=2) + "\n")
        if training_state is not None:
            torch.save(training_state, tmp / "training_state.pt")
        mode = 0o666 & ~_umask()
        for file in tmp.iterdir():  # safetensors writes its file owner-only; the others follow the umask
            file.chmod(mode)
    return folder


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def save_epoch(
    folder: Path,
    epoch: int,
    model: torch.nn.Module,
    candidates: torch.Tensor,
    config: dict,
    training_state: dict | None,
    save_every: int,
    keep: int,
) -> Path:
    """Writes `folder`/epoch-NNNN, points `folder`/last at it and prunes older epoch folders: the newest one
    and the newest `keep` of those whose epoch is a multiple of `save_every` stay."""
    target = save_checkpoint(folder / f"epoch-{epoch:04d}", model, candidates, config, training_state)
    _point_last(folder, target.name)
    kept = sorted(p for p in folder.glob("epoch-*") if int(p.name.split("-")[1]) % save_every == 0)[-keep:]
    for old in folder.glob("epoch-*"):
        if old != target and old not in kept:
            shutil.rmtree(old)
    return target


def _point_last(folder: Path, name: str) -> None:
    """Atomically makes `folder`/last a relative symlink to `name` (or a pointer file naming it)."""
    last = folder / "last"
    if last.is_dir() and not last.is_symlink():  # a full copy, as earlier versions wrote it: keep it as its epoch
        epoch = int(json.loads((last / "config.json").read_text()).get("epoch", 0))
        if (folder / f"epoch-{epoch:04d}").exists():
            shutil.rmtree(last)
        else:
            os.replace(last, folder / f"epoch-{epoch:04d}")
    tmp = folder / ".last.partial"
    tmp.unlink(missing_ok=True)
    try:
        os.symlink(name, tmp, target_is_directory=True)
    except OSError:  # no symlinks on this file system: a pointer file
        tmp.write_text(name + "\n")
    os.replace(tmp, last)


def load_training_state(path: Path) -> dict | None:
    """The training state of a checkpoint folder, or None if it has none."""
    file = Path(path) / "training_state.pt"
    if not file.is_file():
        return None
    return torch.load(file, map_location="cpu", weights_only=True)


def check_resumable(
    run_dir: Path, method: str, current: dict, defaults: dict, operational: tuple[str, ...]
) -> dict | None:
    """The training state in `run_dir`/checkpoints/last to resume from, or None for a fresh run.

    Every setting of `current` (a method's config as a dict) but the `operational` ones must equal the saved
    run's; a setting the saved run does not have (an option added to lmls since) must be at its default, which
    keeps the old behaviour. Otherwise the run is refused rather than continued with other settings."""
    last = last_checkpoint(run_dir)
    if not (last / "config.json").is_file():
        if (Path(run_dir) / "checkpoints").exists():
            raise ConfigError(f"{run_dir}: has checkpoints but no checkpoints/last to resume; choose another --out")
        return None
    record = json.loads((last / "config.json").read_text())
    saved_method = record.get("method", "lmls")
    if saved_method != method:
        raise ConfigError(f"{run_dir}: holds a {saved_method} run, not {method}; choose another --out")
    saved = migrate_config(record["config"], method)
    different = [
        f"{key.rsplit('.', 1)[-1]} (saved {was!r}, now {now!r})"
        for key, was, now in differing_settings(saved, current, defaults, operational)
    ]
    if different:
        raise ConfigError(
            f"{run_dir}: holds a run with different {', '.join(different)}; resume it with the same "
            "settings or choose another --out"
        )
    state = load_training_state(last)
    if state is None:
        raise ConfigError(f"{last}: has no training_state.pt, so the run cannot be resumed; choose another --out")
    return state
