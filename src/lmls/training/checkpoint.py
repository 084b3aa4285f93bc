"""Checkpoints: model.safetensors + config.json (+ training state for resume).

    <run>/checkpoints/last/          the newest, rewritten atomically
    <run>/checkpoints/epoch-0050/    every save_every epochs (the newest few kept)
    <run>/checkpoints/best/          the epoch with the lowest validation InfoNCE loss
        model.safetensors   LMLSModel weights and the planner's candidate actions
        config.json         the training config and what the model expects (encoding, sizes)
        training_state.pt   optimizer, sampler, RNG states (tensors and primitives only)

Nothing is unpickled beyond `torch.load(weights_only=True)`.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from lmls.errors import ConfigError, LmlsError
from lmls.models.encoder import Trunk
from lmls.models.lmls_model import LMLSModel

__all__ = [
    "CANDIDATES_KEY",
    "load_checkpoint",
    "load_checkpoint_config",
    "load_training_state",
    "load_weights",
    "resolve_checkpoint",
    "resume_state",
    "save_checkpoint",
]

CANDIDATES_KEY = "planner.candidates"


def save_checkpoint(
    folder: Path, model: torch.nn.Module, candidates: torch.Tensor, config: dict, training_state: dict | None = None
) -> Path:
    """Writes a checkpoint folder atomically (a temporary sibling, then a rename)."""
    folder = Path(folder)
    tmp = folder.parent / f".{folder.name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    tensors[CANDIDATES_KEY] = candidates.detach().cpu().contiguous().float()
    save_file(tensors, tmp / "model.safetensors")
    (tmp / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    if training_state is not None:
        torch.save(training_state, tmp / "training_state.pt")
    if folder.exists():
        old = folder.parent / f".{folder.name}.old"
        shutil.rmtree(old, ignore_errors=True)
        os.replace(folder, old)
        os.replace(tmp, folder)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, folder)
    return folder


def resolve_checkpoint(path: Path) -> Path:
    """The checkpoint folder of `path`: itself, or a run folder's checkpoints/last."""
    path = Path(path)
    for candidate in (path, path / "checkpoints" / "last"):
        if (candidate / "model.safetensors").is_file() and (candidate / "config.json").is_file():
            return candidate
    raise LmlsError(
        f"{path}: no checkpoint here (expected model.safetensors and config.json, or a run folder "
        "with checkpoints/last)"
    )


def load_checkpoint_config(path: Path) -> dict:
    """The config.json of a checkpoint or run folder, without loading any weights."""
    return json.loads((resolve_checkpoint(path) / "config.json").read_text())


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> tuple[LMLSModel, torch.Tensor, dict]:
    """(model in eval mode, planner candidates (N, |a|), config dict) from a checkpoint or run folder."""
    folder = resolve_checkpoint(path)
    config = load_checkpoint_config(folder)
    method = config.get("method", "lmls")
    if method != "lmls":
        raise LmlsError(
            f"{folder / 'config.json'}: a {method} checkpoint, not an LMLS model; `lmls eval {path}` "
            "evaluates any method, and lmls.control.policies.load_controller loads one"
        )
    try:
        model_info = config["model"]
        model = LMLSModel(
            Trunk(int(model_info.get("pool_grid", 1))),
            int(model_info["embedding_dim"]),
            int(model_info["action_dim"]),
            bool(model_info["standardize_features"]),
        )
    except KeyError as err:
        raise LmlsError(
            f"{folder / 'config.json'}: the field {err} is missing; was it written by lmls train?"
        ) from None
    candidates = load_weights(folder, model)
    return model.to(device).eval(), candidates.to(device), config


def load_weights(folder: Path, model: torch.nn.Module) -> torch.Tensor:
    """Loads a checkpoint folder's model.safetensors into `model`; returns the stored candidate actions."""
    tensors = load_file(Path(folder) / "model.safetensors")
    candidates = tensors.pop(CANDIDATES_KEY, None)
    if candidates is None:
        raise LmlsError(f"{folder / 'model.safetensors'}: has no stored candidate actions ({CANDIDATES_KEY})")
    try:
        model.load_state_dict(tensors)
    except RuntimeError as err:
        raise LmlsError(
            f"{folder / 'model.safetensors'}: does not match its config.json ({' '.join(str(err).split())[:400]})"
        ) from None
    return candidates


def load_training_state(path: Path) -> dict | None:
    """The training state of a checkpoint folder, or None if it has none."""
    file = Path(path) / "training_state.pt"
    if not file.is_file():
        return None
    return torch.load(file, map_location="cpu", weights_only=True)


def _same_setting(saved: object, current: object, default: object) -> bool:
    """Whether a saved setting equals the current one. A sub-config field the saved run does not
    have (added to lmls later) must be at its default, which keeps the old behaviour, so older
    runs still resume unless the new option is used."""
    if isinstance(saved, dict) and isinstance(current, dict):
        defaults = default if isinstance(default, dict) else {}
        return all(
            _same_setting(saved[key], value, defaults.get(key)) if key in saved else value == defaults.get(key)
            for key, value in current.items()
        )
    return saved == current


def resume_state(run_dir: Path, current: dict, defaults: dict, fields: tuple[str, ...]) -> dict | None:
    """The training state in `run_dir`/checkpoints/last to resume from, or None for a fresh run.

    `current` and `defaults` are the run's config and the config's defaults as dicts; every
    field in `fields` must match the saved run's (see `_same_setting`), or the run is refused
    rather than continued with other settings."""
    last = Path(run_dir) / "checkpoints" / "last"
    if not (last / "config.json").is_file():
        return None
    saved = json.loads((last / "config.json").read_text())["config"]
    different = [k for k in fields if not _same_setting(saved.get(k), current.get(k), defaults.get(k))]
    if different:
        raise ConfigError(
            f"{run_dir}: holds a run with different {', '.join(different)}; resume it with the same "
            "settings or choose another --out"
        )
    return load_training_state(last)
