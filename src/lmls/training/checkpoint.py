"""Checkpoints: model.safetensors + config.json (+ training state for resume), as LeRobot keeps them.

    <run>/checkpoints/epoch-0050/    one folder per saved epoch, each written atomically
    <run>/checkpoints/last           a relative symlink to the newest epoch folder (a file naming it where the
                                     file system has no symlinks); every epoch is saved, older ones pruned to
                                     the newest few of every save_every-th
    <run>/checkpoints/best/          the epoch with the lowest validation loss (a copy: it outlives pruning)
        model.safetensors   the model's weights and the planner's candidate actions
        config.json         the training config and what the model expects (encoding, sizes)
        training_state.pt   optimizer, sampler, RNG states (tensors and primitives only)

Every file of a checkpoint has the same permissions (the process's umask applied to rw for all). Nothing is
unpickled beyond `torch.load(weights_only=True)`.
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
    "check_resumable",
    "last_checkpoint",
    "load_checkpoint",
    "load_checkpoint_config",
    "load_training_state",
    "load_weights",
    "migrate_config",
    "resolve_checkpoint",
    "save_checkpoint",
    "save_epoch",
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
    mode = 0o666 & ~_umask()
    for file in tmp.iterdir():  # safetensors writes its file owner-only; the others follow the umask
        file.chmod(mode)
    if folder.exists():
        old = folder.parent / f".{folder.name}.old"
        shutil.rmtree(old, ignore_errors=True)
        os.replace(folder, old)
        os.replace(tmp, folder)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, folder)
    return folder


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _pointed(path: Path) -> Path:
    """`path`, or the epoch folder it names when it is a pointer file (checkpoints/last without symlinks)."""
    if path.is_file() and path.stat().st_size < 256:
        return path.parent / path.read_text().strip()
    return path


def last_checkpoint(run_dir: Path) -> Path:
    """A run folder's newest checkpoint: checkpoints/last (a symlink) or the folder its pointer file names."""
    return _pointed(Path(run_dir) / "checkpoints" / "last")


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


def resolve_checkpoint(path: Path) -> Path:
    """The checkpoint folder of `path`: itself, or a run folder's checkpoints/last."""
    path = _pointed(Path(path))
    for candidate in (path, last_checkpoint(path)):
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


# Where each setting of a run saved before the shared RunConfig lives now (`migrate_config`).
_RUN_FIELDS = (
    "dataset", "encoding", "stride", "goal", "val_fraction", "seed", "mode", "views", "encoder", "augment",
    "gripper_frames", "gripper_weight", "candidates", "out", "device", "cache_dir", "frame_cache", "progress",
    "save_every", "keep_checkpoints", "keep_best",
)  # fmt: skip
_OPTIM_FIELDS = ("epochs", "batch_size", "lr")


def migrate_config(saved: dict, method: str) -> dict:
    """A run's saved training config in today's layout (a nested `run`, LMLS's and BC's `optim`).

    Runs saved before the shared RunConfig kept every setting at the top level, LMLS's goal and validation
    share under `sampler`, and IQL's learning rate as `learning_rate`; their values move, unchanged."""
    if "run" in saved:
        return saved
    saved = dict(saved)
    sampler = dict(saved.get("sampler", {}))
    for name in ("goal", "val_fraction"):
        if name in sampler:
            saved[name] = sampler.pop(name)
    if "sampler" in saved:
        saved["sampler"] = sampler
    if "learning_rate" in saved:
        saved["lr"] = saved.pop("learning_rate")
    migrated: dict = {"run": {k: saved.pop(k) for k in _RUN_FIELDS if k in saved}}
    if method != "iql":
        migrated["optim"] = {k: saved.pop(k) for k in _OPTIM_FIELDS if k in saved}
    return migrated | saved


def _flat(value: dict, prefix: str = "") -> dict[str, object]:
    out: dict[str, object] = {}
    for key, item in value.items():
        out |= _flat(item, f"{prefix}{key}.") if isinstance(item, dict) else {f"{prefix}{key}": item}
    return out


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
    saved, now, default = _flat(migrate_config(record["config"], method)), _flat(current), _flat(defaults)
    different = [
        f"{key.rsplit('.', 1)[-1]} (saved {saved.get(key, default.get(key))!r}, now {value!r})"
        for key, value in now.items()
        if not key.startswith(operational) and saved.get(key, default.get(key)) != value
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
