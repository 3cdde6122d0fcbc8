"""Training-time augmentation of whole batches on their device: random resized crop, then colour jitter.

Every random number comes from the `torch.Generator` passed in (on the CPU), so a seeded
generator reproduces the same augmentation on any device. The jitter follows torchvision's
ColorJitter definitions (brightness scales, contrast blends with the image's mean grey,
saturation with the per-pixel grey, hue rotates in HSV), applied in that fixed order.
"""

from __future__ import annotations

import math

import torch
from torchvision.ops import roi_align
from torchvision.transforms.v2 import functional as TF

from lens_core.regress.config import AugmentConfig

GREY_WEIGHTS = (0.2989, 0.587, 0.114)
"""ITU-R 601 luma weights (torchvision rgb_to_grayscale)."""


def augment_batch(images: torch.Tensor, config: AugmentConfig, generator: torch.Generator) -> torch.Tensor:
    """(B, 3, H, W) in [0, 1] -> the same shape, cropped and resized back, then colour-jittered."""
    if config.crops:
        images = random_resized_crop(images, config.crop_scale, config.crop_aspect, generator)
    return colour_jitter(images, config, generator)


def _uniform(count: int, low: float, high: float, generator: torch.Generator) -> torch.Tensor:
    return low + (high - low) * torch.rand(count, generator=generator, dtype=torch.float64)


def random_resized_crop(images: torch.Tensor, scale: tuple[float, float], aspect: tuple[float, float],
                        generator: torch.Generator) -> torch.Tensor:
    """Crop each image to a random box of area share U[scale] and relative aspect log-U[aspect],
    and resize it back to (H, W): bilinear, one sample per output pixel (roi_align; a crop is never
    larger than the image, so this only enlarges)."""
    batch, _, height, width = images.shape
    area = _uniform(batch, *scale, generator)  # (B,)
    ratio = torch.exp(_uniform(batch, math.log(aspect[0]), math.log(aspect[1]), generator))  # (B,)
    box_w = (width * torch.sqrt(area * ratio)).clamp(max=width)  # (B,)
    box_h = (height * torch.sqrt(area / ratio)).clamp(max=height)  # (B,)
    x0 = torch.rand(batch, generator=generator, dtype=torch.float64) * (width - box_w)
    y0 = torch.rand(batch, generator=generator, dtype=torch.float64) * (height - box_h)
    index = torch.arange(batch, dtype=torch.float64)
    boxes = torch.stack([index, x0, y0, x0 + box_w, y0 + box_h], dim=-1)  # (B, 5) pixel-edge coordinates
    boxes = boxes.to(device=images.device, dtype=images.dtype)
    return roi_align(images, boxes, output_size=(height, width), spatial_scale=1.0, sampling_ratio=1, aligned=True)


def colour_jitter(images: torch.Tensor, config: AugmentConfig, generator: torch.Generator) -> torch.Tensor:
    """Per-image brightness, contrast, saturation and hue changes; (B, 3, H, W) in [0, 1]."""
    batch = images.shape[0]
    kw = {"device": images.device, "dtype": images.dtype}
    weights = torch.tensor(GREY_WEIGHTS, **kw).view(1, 3, 1, 1)
    if config.brightness > 0:
        factor = _uniform(batch, 1 - config.brightness, 1 + config.brightness, generator).to(**kw)
        images = (images * factor.view(-1, 1, 1, 1)).clamp(0.0, 1.0)
    if config.contrast > 0:
        factor = _uniform(batch, 1 - config.contrast, 1 + config.contrast, generator).to(**kw).view(-1, 1, 1, 1)
        mean_grey = (images * weights).sum(1, keepdim=True).mean(dim=(2, 3), keepdim=True)  # (B, 1, 1, 1)
        images = (mean_grey + factor * (images - mean_grey)).clamp(0.0, 1.0)
    if config.saturation > 0:
        factor = _uniform(batch, 1 - config.saturation, 1 + config.saturation, generator).to(**kw).view(-1, 1, 1, 1)
        grey = (images * weights).sum(1, keepdim=True)  # (B, 1, H, W)
        images = (grey + factor * (images - grey)).clamp(0.0, 1.0)
    if config.hue > 0:
        shifts = _uniform(batch, -config.hue, config.hue, generator).tolist()
        images = torch.stack([TF.adjust_hue(image, shift) for image, shift in zip(images, shifts, strict=True)])
    return images
