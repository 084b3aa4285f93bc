"""The paper's image augmentations, batched and driven by an explicit generator.

Training: resize to round(input_size * 240 / 224) (the paper crops 224 from 240),
a random input_size crop, colour jitter of +-20% brightness, contrast and
saturation, and grayscale with probability 0.05. Validation and planning: the
same resize and a centre crop. Images are uint8 (B, H, W, 3) in, float
(B, 3, S, S) in [0, 1] out.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from lmls.data.config import AugmentConfig

__all__ = ["apply_augment", "augment", "augment_params", "center_view", "to_float_images"]


def to_float_images(images: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, size, size) in [0, 1], resized with antialiasing."""
    x = images.permute(0, 3, 1, 2).float() / 255.0
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x.clamp_(0.0, 1.0)


def center_view(images: torch.Tensor, config: AugmentConfig) -> torch.Tensor:
    """Resize and centre-crop (validation and planning)."""
    x = to_float_images(images, config.resize_size)
    offset = (config.resize_size - config.input_size) // 2
    return x[..., offset : offset + config.input_size, offset : offset + config.input_size]


def _gray(x: torch.Tensor) -> torch.Tensor:
    return (0.299 * x[:, 0:1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:3]).expand_as(x)


def augment_params(batch: int, config: AugmentConfig, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """The random draws of `batch` training views: crop offsets, jitter factors, grayscale choices.

    Drawn for a whole batch at once, so data-parallel processes can each apply
    their share of one global batch's draws (`apply_augment` on rows of these)."""
    params: dict[str, torch.Tensor] = {}
    if config.crop and config.resize_size > config.input_size:
        span = config.resize_size - config.input_size + 1
        params["top"] = torch.randint(0, span, (batch,), generator=generator)
        params["left"] = torch.randint(0, span, (batch,), generator=generator)
    if config.jitter > 0:
        low, high = 1.0 - config.jitter, 1.0 + config.jitter
        params["factors"] = torch.rand(batch, 3, generator=generator) * (high - low) + low  # brightness, contrast, sat.
    if config.grayscale_p > 0:
        params["gray"] = torch.rand(batch, generator=generator) < config.grayscale_p
    return params


def apply_augment(images: torch.Tensor, config: AugmentConfig, params: dict[str, torch.Tensor]) -> torch.Tensor:
    """Training views of uint8 (B, H, W, 3) images from `augment_params` draws -> float (B, 3, S, S)."""
    x = to_float_images(images, config.resize_size)
    size = config.input_size
    if "top" in params:
        top, left = params["top"], params["left"]
        x = torch.stack([x[b, :, top[b] : top[b] + size, left[b] : left[b] + size] for b in range(len(x))])
    else:
        offset = (config.resize_size - size) // 2
        x = x[..., offset : offset + size, offset : offset + size]
    if "factors" in params:
        factors = params["factors"]
        x = x * factors[:, 0].view(-1, 1, 1, 1)
        mean = _gray(x).mean(dim=(1, 2, 3), keepdim=True)
        x = (x - mean) * factors[:, 1].view(-1, 1, 1, 1) + mean
        gray = _gray(x)
        x = (x - gray) * factors[:, 2].view(-1, 1, 1, 1) + gray
        x = x.clamp(0.0, 1.0)
    if "gray" in params:
        x = torch.where(params["gray"].view(-1, 1, 1, 1), _gray(x), x)
    return x.contiguous()


def augment(images: torch.Tensor, config: AugmentConfig, generator: torch.Generator) -> torch.Tensor:
    """A random training view of each image (uint8 (B, H, W, 3) -> float (B, 3, S, S))."""
    return apply_augment(images, config, augment_params(len(images), config, generator))
