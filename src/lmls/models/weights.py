"""Pre-trained ResNet-18 trunk weights from a user's local file.

Nothing is downloaded. Supported files:

- `r3m`: R3M's released `model.pt`. The state dict lies under the key 'r3m' with
  keys prefixed `module.convnet.`; language-reward weights beside it are ignored.
  R3M takes images in [0, 255], divides by 255 and applies the ImageNet
  normalisation, which is exactly what `Trunk` does with [0, 1] images.
- `torchvision`: a torchvision ResNet-18 state dict (e.g. `resnet18-f37072fd.pth`),
  optionally wrapped under 'state_dict' or 'model'; the ImageNet classifier (fc) is
  dropped.
- `lmls`: a trunk saved by `lmls pretrain` (safetensors, torchvision key names).

Files are opened with `torch.load(weights_only=True)`: no code in them runs.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from torch import nn

from lmls.errors import ConfigError, LmlsError
from lmls.models.config import TrunkWeights

__all__ = ["apply_trunk_weights", "load_trunk_state_dict"]

log = logging.getLogger(__name__)

R3M_PREFIX = "module.convnet."


def read_safetensors(path: Path, what: str) -> dict[str, torch.Tensor]:
    """The tensors of the safetensors file at `path` (`what` names it in errors); LmlsError when it is missing or
    not a whole safetensors file."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    if not Path(path).is_file():
        raise LmlsError(f"{path}: {what} is missing")
    try:
        return load_file(path)
    except SafetensorError as err:
        raise LmlsError(f"{path}: not a whole safetensors file ({err}); was it truncated?") from None


def _torch_load(path: Path) -> object:
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise LmlsError(f"{path}: weights file is missing") from None
    except Exception as err:  # torch raises UnpicklingError, RuntimeError, ... for bad files
        raise LmlsError(
            f"{path}: cannot be read as a weights-only torch checkpoint ({type(err).__name__}: "
            f"{str(err).splitlines()[0].split('. ')[0]})"
        ) from None


def _unwrap(obj: object, path: Path) -> dict[str, torch.Tensor]:
    if isinstance(obj, dict):
        for key in ("state_dict", "model"):
            if key in obj and isinstance(obj[key], dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise LmlsError(f"{path}: expected a state dict of tensors")
    return obj


def load_trunk_state_dict(kind: TrunkWeights | str, path: Path | None) -> dict[str, torch.Tensor] | None:
    """The trunk state dict (torchvision ResNet-18 key names, no fc) from `path`; None for random."""
    kind = TrunkWeights.parse(kind)
    if kind is TrunkWeights.RANDOM:
        if path is not None:
            raise ConfigError(
                f"weights_path {path} was given but weights is 'random'; pass --weights r3m, "
                "torchvision or lmls to load it"
            )
        return None
    if path is None:
        raise ConfigError(
            f"weights '{kind.value}' needs --weights-path pointing at the local file (nothing is downloaded)"
        )
    path = Path(path)
    if kind is TrunkWeights.LMLS:
        return {k.removeprefix("trunk."): v for k, v in read_safetensors(path, "weights file").items()}
    obj = _torch_load(path)
    if kind is TrunkWeights.R3M:
        if not isinstance(obj, dict) or "r3m" not in obj:
            found = sorted(obj)[:5] if isinstance(obj, dict) else type(obj).__name__
            raise LmlsError(f"{path}: not an R3M model.pt (expected the key 'r3m', found {found})")
        state = _unwrap(obj["r3m"], path)
        trunk = {k[len(R3M_PREFIX) :]: v for k, v in state.items() if k.startswith(R3M_PREFIX)}
        if not trunk:
            raise LmlsError(f"{path}: no '{R3M_PREFIX}*' keys under 'r3m'")
    else:
        trunk = _unwrap(obj, path)
    return {k: v for k, v in trunk.items() if not k.startswith("fc.")}


def apply_trunk_weights(resnet: nn.Module, state: dict[str, torch.Tensor], path: Path | None) -> None:
    """Loads `state` into a torchvision ResNet-18 without fc; every key must match."""
    expected = {k for k in resnet.state_dict() if not k.startswith("fc.")}
    missing = sorted(expected - set(state))
    unexpected = sorted(set(state) - expected)
    if missing or unexpected:
        raise LmlsError(
            f"{path}: not a ResNet-18 trunk: missing {missing[:3]}{'...' if len(missing) > 3 else ''}, "
            f"unexpected {unexpected[:3]}{'...' if len(unexpected) > 3 else ''}"
        )
    shapes = {k: v.shape for k, v in resnet.state_dict().items()}
    wrong = [k for k, v in state.items() if v.shape != shapes[k]]
    if wrong:
        raise LmlsError(
            f"{path}: {wrong[0]} has shape {tuple(state[wrong[0]].shape)}, expected "
            f"{tuple(shapes[wrong[0]])} (is it a ResNet-18?)"
        )
    resnet.load_state_dict(state, strict=False)
