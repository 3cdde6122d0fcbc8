"""CoordiNet (Moreau et al., WACV 2022), the camera pose regressor of LENS (sec. 3.5).

backbone features -> CoordConv layers (features + normalised x, y channels, Liu et al. 2018) ->
- translation: a translation per feature location, pooled with softmax confidence weights;
- rotation: a quaternion (w first) from the globally pooled features, normalised, w >= 0;
- uncertainty: log-variances of the translation (3 or 1) and of the rotation (1).

The backbone is a torchvision EfficientNet-b0..b3 (CoordiNet's is b3), EfficientNet-Lite0
(lens_core.regress.efficientnet_lite), MobileNetV2 or MobileNetV3-small,
built with random weights, with ImageNet weights (`CoordiNetConfig.pretrained`: torchvision's file,
sha256-checked first, lens_core.regress.weights) or with weights read from a local file; nothing is
downloaded. Images are normalised inside `forward` as the pretrained weights expect
(`input_normalisation`: the ImageNet mean and std; TensorFlow's for EfficientNet-Lite0).
"""

from __future__ import annotations

import math
import pickle
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
import torchvision
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import nn

from lens_core.checkpoint_files import load_matching_state
from lens_core.regress.config import BACKBONES, CoordiNetConfig
from lens_core.regress.efficientnet_lite import (
    LITE0_INPUT_MEAN,
    LITE0_INPUT_STD,
    efficientnet_lite0_features,
    torchvision_keys,
)
from lens_core.regress.errors import RegressError
from lens_core.regress.weights import ensure_pretrained_weights

BACKBONE_CHANNELS = {
    "efficientnet_b0": 1280,
    "efficientnet_b1": 1280,
    "efficientnet_b2": 1408,
    "efficientnet_b3": 1536,
    "efficientnet_lite0": 1280,
    "mobilenet_v2": 1280,
    "mobilenet_v3_small": 576,
}
"""Channels of each backbone's last feature map (stride 32)."""
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def input_normalisation(backbone: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(mean, std) per channel of images in [0, 1] that `backbone`'s ImageNet weights expect: torchvision's
    ImageNet statistics, or TensorFlow's (x - 127) / 128 for EfficientNet-Lite0."""
    if backbone == "efficientnet_lite0":
        return LITE0_INPUT_MEAN, LITE0_INPUT_STD
    return IMAGENET_MEAN, IMAGENET_STD


@dataclass
class PosePrediction:
    """CoordiNet outputs for a batch, in the regressor's normalised pose frame.

    Uncertainty (the heteroscedastic loss, lens_core.regress.loss): sigma_t^2 is fitted to the
    squared translation error per axis, a variance; sigma_R^2 is fitted to the rotation angle
    itself (the minimiser of theta / s + log s is s = E[theta]), so it is in radians.
    """

    translation: torch.Tensor
    """(B, 3) camera centre in the normalised frame."""
    quaternion: torch.Tensor
    """(B, 4) camera-to-world rotation, unit, w first, w >= 0."""
    translation_log_variance: torch.Tensor
    """(B, 3) log sigma_t^2 per axis (the three columns are equal for a shared variance)."""
    rotation_log_variance: torch.Tensor
    """(B,) log sigma_R^2."""

    @property
    def translation_variance(self) -> torch.Tensor:
        """(B, 3) sigma_t^2, normalised units squared."""
        return self.translation_log_variance.exp()

    @property
    def rotation_variance(self) -> torch.Tensor:
        """(B,) sigma_R^2, radians (the expected rotation angle)."""
        return self.rotation_log_variance.exp()

    def covariance(self) -> torch.Tensor:
        """(B, 6, 6) block-diagonal covariance of (translation, axis-angle rotation error).

        Translation block: diag(sigma_t^2). Rotation block: v I_3 for an isotropic Gaussian
        axis-angle error r ~ N(0, v I_3), whose angle |r| has mean 2 sqrt(2 v / pi) (a chi
        distribution with 3 degrees of freedom); matching that mean to sigma_R^2 gives
        v = pi (sigma_R^2)^2 / 8. Positive-definite since every variance is an exponential.
        """
        return torch.diag_embed(self.covariance_diagonal())

    def covariance_diagonal(self) -> torch.Tensor:
        """(B, 6) the diagonal of `covariance()`: sigma_t^2 per axis, then pi (sigma_R^2)^2 / 8 three times."""
        rotation = math.pi * self.rotation_variance**2 / 8  # (B,)
        return torch.cat([self.translation_variance, rotation[:, None].expand(-1, 3)], dim=-1)  # (B, 6)

    def detach(self) -> PosePrediction:
        return PosePrediction(
            self.translation.detach(), self.quaternion.detach(),
            self.translation_log_variance.detach(), self.rotation_log_variance.detach(),
        )


def build_backbone(name: str, pretrained: bool = False) -> tuple[nn.Module, int]:
    """A torchvision feature extractor and its output channels: random weights, or (pretrained)
    the ImageNet file's, after its sha256 check (RegressError naming the file and the fetch command
    when it is missing or wrong)."""
    if name not in BACKBONES:
        raise ValueError(f"backbone: unknown backbone {name!r}, expected one of {BACKBONES}")
    if name == "efficientnet_lite0":
        features = efficientnet_lite0_features()
    else:
        features = getattr(torchvision.models, name)(weights=None).features
    if pretrained:
        load_backbone_weights(features, ensure_pretrained_weights(name))
    return features, BACKBONE_CHANNELS[name]


def read_weights_file(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors of a local `.safetensors` file, or of a torchvision `.pth` / `.pt` state dict.

    `.pth` files are read with torch.load(weights_only=True): tensors only, no code runs.
    """
    path = Path(path)
    if not path.is_file():
        raise RegressError(path, "backbone weights file not found")
    try:
        if path.suffix == ".safetensors":
            return load_file(str(path))
        if path.suffix in (".pth", ".pt"):
            state = torch.load(path, map_location="cpu", weights_only=True)
        else:
            raise RegressError(path, "backbone weights: expected a .safetensors, .pth or .pt file")
    except (SafetensorError, OSError, RuntimeError, ValueError, pickle.UnpicklingError, EOFError) as exc:
        if isinstance(exc, RegressError):
            raise
        raise RegressError(path, f"not a readable weights file: {exc}") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise RegressError(path, "expected a state dict mapping names to tensors")
    return state


def load_backbone_weights(features: nn.Module, path: str | Path) -> None:
    """Load a torchvision classifier's weights (keys `features.*`; `classifier.*` ignored), a bare
    feature-extractor state dict, or efficientnet_pytorch's EfficientNet-Lite0 (`_conv_stem.*`, ...)
    into `features`, naming any mismatch."""
    tensors = read_weights_file(path)
    if "_conv_stem.weight" in tensors:
        tensors = torchvision_keys(tensors, features, str(path))
    if any(key.startswith("features.") for key in tensors):
        tensors = {key.removeprefix("features."): v for key, v in tensors.items() if key.startswith("features.")}
    load_matching_state(features, tensors, Path(path), RegressError,
                        "backbone weights do not match the backbone", shown=4)


def coordinate_channels(features: torch.Tensor) -> torch.Tensor:
    """(B, C, h, w) -> (B, 2, h, w): x and y of each cell centre, in [-1, 1] (CoordConv)."""
    batch, _, height, width = features.shape
    kw = {"device": features.device, "dtype": features.dtype}
    xs = (torch.arange(width, **kw) + 0.5) / width * 2 - 1  # (w,)
    ys = (torch.arange(height, **kw) + 0.5) / height * 2 - 1  # (h,)
    grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"))  # (2, h, w)
    return grid.expand(batch, -1, -1, -1)


class CoordConv(nn.Module):
    """3x3 convolution over the features with appended coordinate channels, then BN and ReLU."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels + 2, out_channels, 3, padding=1, bias=False)
        self.norm = nn.BatchNorm2d(out_channels)

    def forward(self, features: torch.Tensor) -> torch.Tensor:  # (B, C, h, w) -> (B, C', h, w)
        return F.relu(self.norm(self.conv(torch.cat([features, coordinate_channels(features)], dim=1))))


class LogVariance(nn.Module):
    """Linear log-variance head with a smooth floor; starts at a constant (zero weights)."""

    def __init__(self, in_features: int, outputs: int, initial: float, floor: float) -> None:
        super().__init__()
        self.linear = nn.Linear(in_features, outputs)
        self.floor = floor
        nn.init.zeros_(self.linear.weight)
        nn.init.constant_(self.linear.bias, floor + math.log(math.expm1(initial - floor)))  # softplus^-1

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:  # (B, C) -> (B, outputs)
        return self.floor + F.softplus(self.linear(pooled) - self.floor)


class CoordiNet(nn.Module):
    """Images (B, 3, H, W) in [0, 1] -> PosePrediction.

    backbone_weights: a local weights file for the backbone (overrides config.pretrained).
    initial_weights: False builds the backbone with random weights whatever config.pretrained says,
    for a model whose every weight is about to be loaded from a checkpoint (no ImageNet file needed).
    """

    def __init__(self, config: CoordiNetConfig, backbone_weights: str | Path | None = None,
                 initial_weights: bool = True) -> None:
        super().__init__()
        self.config = config
        pretrained = config.pretrained and initial_weights and backbone_weights is None
        self.features, channels = build_backbone(config.backbone, pretrained)
        if backbone_weights is not None and initial_weights:
            load_backbone_weights(self.features, backbone_weights)
        mean, std = input_normalisation(config.backbone)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)
        layers = []
        for width in config.head_channels:
            layers.append(CoordConv(channels, width))
            channels = width
        self.head = nn.Sequential(*layers)
        self.translation_map = nn.Conv2d(channels, 3, 1)
        self.confidence_map = nn.Conv2d(channels, 1, 1)
        self.rotation = nn.Linear(channels, 4)
        with torch.no_grad():
            self.rotation.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))  # start near the identity
        floor = config.min_log_variance
        self.translation_log_variance = LogVariance(
            channels, config.translation_variances, config.init_translation_log_variance, floor
        )
        self.rotation_log_variance = LogVariance(channels, 1, config.init_rotation_log_variance, floor)

    def forward(self, images: torch.Tensor) -> PosePrediction:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images: expected shape (B, 3, H, W), got {tuple(images.shape)}")
        features = self.head(self.features((images - self.mean) / self.std))  # (B, C, h, w)
        translations = self.translation_map(features).flatten(2)  # (B, 3, h*w)
        confidence = torch.softmax(self.confidence_map(features).flatten(2), dim=-1)  # (B, 1, h*w)
        translation = (translations * confidence).sum(-1)  # (B, 3) confidence-weighted pooling
        pooled = features.mean(dim=(2, 3))  # (B, C)
        quaternion = canonical_quaternion(F.normalize(self.rotation(pooled), dim=-1))  # (B, 4)
        translation_log_variance = self.translation_log_variance(pooled).expand(-1, 3)  # (B, 3)
        rotation_log_variance = self.rotation_log_variance(pooled).squeeze(-1)  # (B,)
        return PosePrediction(translation, quaternion, translation_log_variance, rotation_log_variance)


def recalibrate_batchnorm(model: nn.Module, image_batches: Iterable[torch.Tensor]) -> int:
    """Recompute every BatchNorm's running statistics as the plain average over `image_batches`.

    Running averages lag behind weights that change quickly (MobileNetV3 keeps 1% of each new
    batch), so predictions in eval mode can be far worse than in training. Here only the
    BatchNorm layers run in training mode (stochastic depth and dropout stay off), without
    gradients. Returns the number of images seen (0: nothing changed).
    """
    norms = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    if not norms:
        return 0
    device = next(model.parameters()).device
    was_training, momenta = model.training, [m.momentum for m in norms]
    saved = [(m.running_mean.clone(), m.running_var.clone(), m.num_batches_tracked.clone()) for m in norms]
    seen = 0
    model.eval()
    for norm in norms:
        norm.reset_running_stats()
        norm.momentum = None  # cumulative average
        norm.train()
    try:
        with torch.no_grad():
            for images in image_batches:
                model(images.to(device))
                seen += images.shape[0]
    finally:
        for norm, momentum, (mean, var, count) in zip(norms, momenta, saved, strict=True):
            norm.momentum = momentum
            if seen == 0:  # no batch came: put the old statistics back
                norm.running_mean.copy_(mean)
                norm.running_var.copy_(var)
                norm.num_batches_tracked.copy_(count)
        model.train(was_training)
    return seen


def canonical_quaternion(quaternion: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions flipped to w >= 0 (q and -q are the same rotation)."""
    sign = torch.where(quaternion[..., :1] < 0, -1.0, 1.0).to(quaternion.dtype)
    return quaternion * sign


def default_device() -> torch.device:
    """CUDA when present, else the CPU."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")
