"""The image encoder R: a ResNet-18 trunk and a projection head, L2-normalised.

    trunk: torchvision ResNet-18 without its classifier, (B, 3, H, W) in [0, 1] -> (B, 512)
    head:  ReLU -> Linear(512, 128)                                  (paper, supplement)
    i = head(trunk(I)) / |head(trunk(I))|

`pool_grid` k > 1 replaces the trunk's global average pool by a k x k average
pool (features 512 k^2, channel-major): a frozen trunk then still says where
things are in the image, which a global average mostly discards.

The trunk applies the ImageNet normalisation itself, which is R3M's preprocessing
(R3M divides 0-255 input by 255, then normalises) and torchvision's. With a
frozen trunk, `ProjectionHead` can standardise the features with dataset
statistics first, so that a few features of large scale do not decide the
embedding.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from lmls.models.config import ENCODER_PATHS, EncoderConfig, TrunkWeights
from lmls.models.weights import apply_trunk_weights, load_trunk_state_dict

__all__ = [
    "BF16_FLAGS",
    "TRUNK_DIM",
    "Encoder",
    "ProjectionHead",
    "Trunk",
    "available_path",
    "cpu_flags",
    "encoder_path",
    "inference_trunk",
    "int8_trunk",
    "make_trunk",
]

log = logging.getLogger(__name__)

TRUNK_DIM = 512
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Trunk(nn.Module):
    """ResNet-18 up to average pooling (global, or a pool_grid x pool_grid grid), ImageNet normalisation built in."""

    def __init__(self, pool_grid: int = 1) -> None:
        super().__init__()
        from torchvision.models import resnet18

        self.resnet = resnet18(weights=None)
        self.resnet.avgpool = nn.AdaptiveAvgPool2d(pool_grid)
        self.resnet.fc = nn.Identity()
        self.pool_grid = pool_grid
        self.feature_dim = TRUNK_DIM * pool_grid * pool_grid
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) float in [0, 1] -> (B, feature_dim) features."""
        return self.resnet((images - self.mean) / self.std)


def make_trunk(
    weights: TrunkWeights | str = TrunkWeights.RANDOM,
    path: Path | None = None,
    pool_grid: int = 1,
    state: dict[str, torch.Tensor] | None = None,
) -> Trunk:
    """A ResNet-18 trunk with the requested weights (random init is logged as a warning); `state`: the weights
    already read from `path` by `load_trunk_state_dict`."""
    trunk = Trunk(pool_grid)
    if state is None:
        state = load_trunk_state_dict(weights, path)
    if state is None:
        log.warning(
            "ResNet-18 trunk is RANDOMLY INITIALISED: expect a weak representation; pass --weights "
            "r3m/torchvision/lmls with --weights-path, or build one with `lmls pretrain`"
        )
    else:
        apply_trunk_weights(trunk.resnet, state, path)
    return trunk


def inference_trunk(trunk: Trunk, input_size: int, device: torch.device) -> nn.Module:
    """The trunk for inference at `input_size`: on a CPU traced, frozen and optimised (batch norm folded into the
    convolutions; ~1.6x the eager trunk's images/s at 128 px on one core, features equal to ~1e-5), elsewhere or
    where tracing cannot run (e.g. a pool grid that does not divide the feature map) the eager trunk."""
    import warnings

    trunk = trunk.eval()
    if device.type != "cpu":
        return trunk
    example = torch.zeros(1, 3, input_size, input_size, device=device)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(trunk, example)
        optimized = torch.jit.optimize_for_inference(torch.jit.freeze(traced))
        try:
            optimized(example)
        except RuntimeError as err:
            log.info("using the eager trunk for inference (tracing failed: %s)", str(err).splitlines()[-1])
            return trunk
        return optimized


BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})
"""CPU flags of native bf16 matrix instructions; without them oneDNN emulates bf16, several times slower than
fp32."""
_FELL_BACK: set[str] = set()


def cpu_flags() -> set[str]:
    """This CPU's flags (/proc/cpuinfo)."""
    from lmls.machine import cpuinfo

    return cpuinfo()[1]


def available_path(path: str, device: torch.device) -> str:
    """The encoder path that runs for `path` on `device`: `path` itself, except bf16 on a CPU without native bf16
    instructions (`BF16_FLAGS`), which falls back to fp32 channels-last and says so once per process."""
    if path != "bf16" or device.type != "cpu" or cpu_flags() & BF16_FLAGS:
        return path
    if path not in _FELL_BACK:
        _FELL_BACK.add(path)
        log.warning(
            "encoder path bf16: this CPU has no native bf16 instructions (AVX-512 BF16 or AMX), where bf16 is "
            "emulated and slower than fp32; running the fp32 channels-last path instead"
        )
    return "channels-last"


class _ChannelsLast(nn.Module):
    """The eager trunk in channels-last memory, optionally under CPU bf16 autocast (features returned as fp32)."""

    def __init__(self, trunk: Trunk, bf16: bool) -> None:
        super().__init__()
        self.trunk = copy.deepcopy(trunk).eval().to(memory_format=torch.channels_last)
        self.bf16 = bf16

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        images = images.contiguous(memory_format=torch.channels_last)
        with torch.autocast(images.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            return self.trunk(images).float()


def encoder_path(
    trunk: Trunk, input_size: int, device: torch.device, path: str = "traced", calibration: torch.Tensor | None = None
) -> nn.Module:
    """The trunk as `path` runs it for inference: traced (`inference_trunk`, the default), eager (the fp32
    reference), channels-last (eager fp32, NHWC memory), compile (torch.compile, inductor; compiled on the first
    call, once per process), bf16 (channels-last under bf16 autocast, features in fp32; on a CPU without
    bf16 instructions the fp32 channels-last path, `available_path`) or int8 (`int8_trunk`: post-training
    static quantization calibrated on `calibration`, CPU only). Every path takes and returns what `Trunk`
    does."""
    if path not in ENCODER_PATHS:
        raise ValueError(f"unknown encoder path {path!r}; valid: {', '.join(ENCODER_PATHS)}")
    path = available_path(path, device)
    trunk = trunk.eval()
    if path == "traced":
        return inference_trunk(trunk, input_size, device)
    if path == "eager":
        return trunk
    if path == "int8":
        if calibration is None:
            raise ValueError("the int8 trunk needs calibration images (B, 3, S, S) in [0, 1]")
        return int8_trunk(trunk, calibration, device)
    if path == "compile":
        compiled = torch.compile(copy.deepcopy(trunk))
        with torch.no_grad():
            compiled(torch.zeros(1, 3, input_size, input_size, device=device))  # compile now, not at step 1
        return compiled
    return _ChannelsLast(trunk, bf16=path == "bf16")


def _block_forward(self: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """torchvision's BasicBlock.forward, with a ReLU module of its own after the residual add (`relu_out`)."""
    identity = x if self.downsample is None else self.downsample(x)
    out = self.relu(self.bn1(self.conv1(x)))
    out = self.bn2(self.conv2(out))
    return self.relu_out(out + identity)


def int8_trunk(trunk: Trunk, calibration: torch.Tensor, device: torch.device) -> nn.Module:
    """The trunk quantized to int8 by PyTorch's PT2E flow (torchao's X86InductorQuantizer: int8 activations,
    per-channel int8 weights, batch norm folded), its activation ranges observed on `calibration` (B, 3, S, S)
    in [0, 1], then compiled by inductor with frozen weights into oneDNN's int8 kernels (at load, once per
    process). Needs `pip install 'lmls[int8]'`; CPU only.

    torchvision's BasicBlock calls one ReLU module twice, after its first convolution and after the residual
    add; the quantizer groups a module's calls into one partition and refuses a partition with two outputs, so
    each block gets a second ReLU module for the add (the same function)."""
    from torchvision.models.resnet import BasicBlock

    try:
        import torchao.quantization.pt2e.quantizer.x86_inductor_quantizer as x86
        from torchao.quantization.pt2e.quantize_pt2e import convert_pt2e, prepare_pt2e
    except ImportError as err:
        raise ImportError(f"the int8 encoder needs torchao ({err}): pip install 'lmls[int8]'") from None
    if device.type != "cpu":
        raise ValueError(f"the int8 encoder runs on the CPU only, not {device}")
    model = copy.deepcopy(trunk).eval()
    for block in model.modules():
        if isinstance(block, BasicBlock):
            block.relu_out = nn.ReLU()
            block.forward = _block_forward.__get__(block)
    batch = torch.export.Dim("batch", min=1, max=4096)
    with torch.no_grad():
        exported = torch.export.export(model, (calibration[:2],), dynamic_shapes={"images": {0: batch}}).module()
        quantizer = x86.X86InductorQuantizer().set_global(x86.get_default_x86_inductor_quantization_config())
        prepared = prepare_pt2e(exported, quantizer)
        for start in range(0, len(calibration), 32):
            prepared(calibration[start : start + 32])
        quantized = _Frozen(torch.compile(convert_pt2e(prepared)))
        quantized(calibration[:1])  # compile now, for one image and for a batch
        quantized(calibration[:2])
    return quantized


class _Frozen(nn.Module):
    """Runs a compiled module with inductor's freezing on (weights as constants: what lowers quantized convolutions
    to oneDNN's int8 kernels), for every compilation it makes, and only for those."""

    def __init__(self, compiled: nn.Module) -> None:
        super().__init__()
        self.compiled = compiled

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        import torch._inductor.config as inductor_config

        with inductor_config.patch(freezing=True):
            return self.compiled(images)


def std_floor(std: torch.Tensor, fraction: float = 0.01) -> torch.Tensor:
    """Per-feature std for standardising, floored at `fraction` of the mean std (0: at 1e-6 only).

    A trunk feature that is (nearly) constant in the frames the statistics come from, e.g. a
    ReLU cell that is zero there, would otherwise be divided by about 0, and on an augmented view
    its z-score would be huge, so that a single feature decided the embedding.
    """
    return std.clamp_min(max(1e-6, fraction * float(std.mean())))


class ProjectionHead(nn.Module):
    """Trunk features (B, F) -> L2-normalised embeddings (B, D): [standardise] -> ReLU -> Linear."""

    def __init__(self, embedding_dim: int = 128, in_dim: int = TRUNK_DIM, standardize: bool = True) -> None:
        super().__init__()
        self.standardize = standardize
        self.register_buffer("feature_mean", torch.zeros(in_dim))
        self.register_buffer("feature_std", torch.ones(in_dim))
        self.linear = nn.Linear(in_dim, embedding_dim)

    def set_feature_stats(self, mean: torch.Tensor, std: torch.Tensor, floor: float = 0.01) -> None:
        """Uses these per-feature statistics to standardise inputs (ignored if not `standardize`)."""
        self.feature_mean.copy_(mean)
        self.feature_std.copy_(std_floor(std, floor))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if self.standardize:
            features = (features - self.feature_mean) / self.feature_std
        return F.normalize(self.linear(F.relu(features)), dim=-1)


class Encoder(nn.Module):
    """R(I) = head(trunk(I)), L2-normalised."""

    def __init__(self, trunk: Trunk, head: ProjectionHead) -> None:
        super().__init__()
        self.trunk = trunk
        self.head = head

    @classmethod
    def from_config(cls, config: EncoderConfig) -> Encoder:
        return cls(
            trunk := make_trunk(config.weights, config.weights_path, config.pool_grid),
            ProjectionHead(config.embedding_dim, trunk.feature_dim, config.standardize_features),
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) float in [0, 1] -> (B, D) unit embeddings."""
        return self.head(self.trunk(images))
