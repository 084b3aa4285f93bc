"""Reading checkpoints: model.safetensors + config.json, loadable with one call by models and controllers.

A checkpoint folder holds the model's weights with the planner's candidate
actions (`CANDIDATES_KEY`) in model.safetensors and, in config.json, the
training config and what the model expects (encoding, sizes). A run folder's
checkpoints/last is a symlink to its newest epoch folder, or a small file naming
it where the file system has no symlinks. Writing them is `lmls.training.checkpoint`'s.
Nothing is unpickled.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from lmls.errors import LmlsError
from lmls.models.encoder import Trunk
from lmls.models.lmls_model import LMLSModel
from lmls.models.weights import read_safetensors

__all__ = [
    "CANDIDATES_KEY",
    "checkpoint_digest",
    "last_checkpoint",
    "load_candidates",
    "load_checkpoint",
    "load_checkpoint_config",
    "load_iql",
    "load_policy",
    "load_weights",
    "migrate_config",
    "resolve_checkpoint",
]

CANDIDATES_KEY = "planner.candidates"


def _pointed(path: Path) -> Path:
    """`path`, or the epoch folder it names when it is a pointer file (checkpoints/last without symlinks)."""
    if path.is_file() and path.stat().st_size < 256:
        return path.parent / path.read_text().strip()
    return path


def last_checkpoint(run_dir: Path) -> Path:
    """A run folder's newest checkpoint: checkpoints/last (a symlink) or the folder its pointer file names."""
    return _pointed(Path(run_dir) / "checkpoints" / "last")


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


def checkpoint_digest(path: Path) -> str:
    """A checkpoint's identity: the SHA-1 of its config.json and model.safetensors (16 hex digits). Two
    checkpoints with one digest are the same file pair wherever they lie; a run trained again at the same path
    gets another (its config records the epoch's metrics and what it learned)."""
    folder = resolve_checkpoint(path)
    digest = hashlib.sha1()
    for name in ("config.json", "model.safetensors"):
        with (folder / name).open("rb") as handle:
            while block := handle.read(1 << 22):
                digest.update(block)
    return digest.hexdigest()[:16]


def load_checkpoint_config(path: Path) -> dict:
    """The config.json of a checkpoint or run folder, without loading any weights; LmlsError naming the file when
    it is not JSON, not an object, or has no `model` object (what every lmls checkpoint records of its model)."""
    file = resolve_checkpoint(path) / "config.json"
    try:
        config = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise LmlsError(f"{file}: not valid JSON ({err}); was it written by lmls train?") from None
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        got = "has no 'model' object" if isinstance(config, dict) else f"is a JSON {type(config).__name__}"
        raise LmlsError(f"{file}: {got}; a checkpoint's config.json records its model there (written by lmls train)")
    return config


def load_checkpoint(path: Path, device: torch.device | str = "cpu") -> tuple[LMLSModel, torch.Tensor, dict]:
    """(model in eval mode, planner candidates (N, |a|), config dict) from a checkpoint or run folder."""
    folder = resolve_checkpoint(path)
    config = load_checkpoint_config(folder)
    method = config.get("method", "lmls")
    if method != "lmls":
        raise LmlsError(
            f"{folder / 'config.json'}: a {method} checkpoint, not an LMLS model; `lmls eval {path}` "
            "evaluates any method, and lmls.control.loading.load_controller loads one"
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


def load_candidates(folder: Path) -> torch.Tensor:
    """(N, |a|) the candidate actions stored in a checkpoint folder's model.safetensors, without its model."""
    from safetensors import safe_open

    file = Path(folder) / "model.safetensors"
    with safe_open(str(file), framework="pt") as handle:
        if CANDIDATES_KEY not in handle.keys():  # noqa: SIM118 (safe_open has keys(), not __contains__)
            raise LmlsError(f"{file}: has no stored candidate actions ({CANDIDATES_KEY})")
        return handle.get_tensor(CANDIDATES_KEY)


def load_weights(folder: Path, model: torch.nn.Module) -> torch.Tensor:
    """Loads a checkpoint folder's model.safetensors into `model`; returns the stored candidate actions."""
    tensors = read_safetensors(Path(folder) / "model.safetensors", "the checkpoint's weights file")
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


def load_policy(path: Path | str, device: torch.device | str = "cpu") -> tuple[torch.nn.Module, torch.Tensor, dict]:
    """(BC or IBC network in eval mode, stored training actions, config dict) from a checkpoint or run folder."""
    from lmls.models.baselines import make_policy_network

    folder = resolve_checkpoint(Path(path))
    saved = load_checkpoint_config(folder)
    name = saved.get("method", "lmls")
    if name not in ("bc", "ibc"):
        raise LmlsError(f"{folder / 'config.json'}: a {name} checkpoint, not BC or IBC; valid: bc, ibc")
    info = saved["model"]
    model = make_policy_network(name, Trunk(int(info.get("pool_grid", 1))), int(info["action_dim"]), info)
    candidates = load_weights(folder, model)
    return model.to(device).eval(), candidates.to(device), saved


def load_iql(path: Path | str, device: str = "cpu") -> tuple[torch.nn.Module, Any, torch.Tensor, dict]:
    """(IQLPolicy, the d3rlpy algorithm whose actor it holds, stored actions, config) from a checkpoint."""
    from lmls.models.baselines import IQLPolicy, import_d3rlpy

    d3rlpy = import_d3rlpy()
    folder = resolve_checkpoint(Path(path))
    saved = load_checkpoint_config(folder)
    if saved.get("method") != "iql":
        raise LmlsError(f"{folder / 'config.json'}: a {saved.get('method', 'lmls')} checkpoint, not IQL")
    info = saved["model"]
    cuda = device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())
    algo = d3rlpy.algos.IQLConfig.deserialize_from_dict(info["d3rlpy_config"]).create(
        device="cuda:0" if cuda else "cpu:0"
    )
    algo.create_impl((int(info["observation_dim"]),), int(info["action_dim"]))
    policy = IQLPolicy(Trunk(int(info.get("pool_grid", 1))), int(info["pca_dim"]), algo.impl.modules.policy)
    candidates = load_weights(folder, policy)
    return policy.to(torch.device("cuda" if cuda else "cpu")).eval(), algo, candidates, saved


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
