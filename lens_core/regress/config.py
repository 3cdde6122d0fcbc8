"""Configuration of the CoordiNet pose regressor and of its training, with the presets.

Presets:
- `paper`: CoordiNet's default EfficientNet-b3 backbone (Moreau et al., WACV 2022; LENS sec.
  3.5) at 240x320. The image size, head widths and optimiser settings are this project's
  choices, not numbers from the papers.
- `cpu`: a MobileNetV2 that starts from torchvision's ImageNet weights (IMAGENET1K_V1, fetched by
  `make install`; lens_core.regress.weights), at 60x80, sized for a few minutes of training on 2 CPU
  cores. Pretraining is the first lever on small scenes: on a held-out split of 7-Scenes redkitchen
  it took a plain MobileNetV2 regressor from 0.40 m to 0.26 m (../shared/DESIGN.md, measured facts).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from lens_core.config_checks import build_section, require_non_negative, require_positive
from lens_core.regress.weights import PRETRAINED_WEIGHTS

BACKBONES = (
    "efficientnet_b0",
    "efficientnet_b1",
    "efficientnet_b2",
    "efficientnet_b3",
    "efficientnet_lite0",
    "mobilenet_v2",
    "mobilenet_v3_small",
)
PRESETS = ("paper", "cpu")


@dataclass(frozen=True)
class CoordiNetConfig:
    """The network: backbone, input size, CoordConv head and the pose and uncertainty outputs."""

    backbone: str = "efficientnet_b3"
    """torchvision feature extractor, one of BACKBONES (CoordiNet: EfficientNet-b3)."""
    pretrained: bool = False
    """Start the backbone from ImageNet weights (torchvision's IMAGENET1K_V1 file, sha256-checked and
    read with torch.load(weights_only=True) from $TORCH_HOME/hub/checkpoints; `make install` puts it
    there). Only backbones in lens_core.regress.weights.PRETRAINED_WEIGHTS have them. Only a fresh
    model reads the file: a checkpoint holds the trained weights and reloads without it."""
    image_height: int = 240
    """Rows of the network input; every image is resized (or cropped and resized) to this."""
    image_width: int = 320
    """Columns of the network input."""
    head_channels: tuple[int, ...] = (256, 256)
    """Output widths of the CoordConv layers (3x3 conv over features + x, y channels, BN, ReLU)."""
    translation_variances: int = 3
    """3: one variance per axis; 1: one variance shared by the three axes."""
    init_translation_log_variance: float = 0.0
    """log sigma_t^2 the network starts from (the head's weights start at zero)."""
    init_rotation_log_variance: float = 0.0
    """log sigma_R^2 the network starts from."""
    min_log_variance: float = -10.0
    """Smooth floor of every log-variance (min + softplus(raw - min)), so the loss stays bounded
    below when a training error reaches zero."""
    translation_radius: float | None = 1.0
    """Pose representation: camera centres are regressed as (c - centre) * scale, with the real
    training centres fitted into a sphere of this radius; None regresses scene coordinates."""
    translation_weight: float = 1.0
    """Weight of the translation term of the heteroscedastic loss."""
    rotation_weight: float = 1.0
    """Weight of the rotation term of the heteroscedastic loss."""

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(f"model.backbone: unknown backbone {self.backbone!r}, expected one of {BACKBONES}")
        if self.pretrained and self.backbone not in PRETRAINED_WEIGHTS:
            raise ValueError(f"model.pretrained: no ImageNet weights known for backbone {self.backbone!r}; "
                             f"pretrained backbones: {sorted(PRETRAINED_WEIGHTS)}")
        require_positive(self, "image_height", "image_width")
        object.__setattr__(self, "head_channels", tuple(int(c) for c in self.head_channels))
        if not self.head_channels or min(self.head_channels) <= 0:
            raise ValueError(f"model.head_channels: need at least one positive width, got {self.head_channels}")
        if self.translation_variances not in (1, 3):
            raise ValueError(f"model.translation_variances: must be 1 or 3, got {self.translation_variances}")
        for name in ("init_translation_log_variance", "init_rotation_log_variance"):
            if not getattr(self, name) > self.min_log_variance:
                raise ValueError(f"model.{name}: must exceed min_log_variance = {self.min_log_variance}")
        if self.translation_radius is not None and not self.translation_radius > 0:
            raise ValueError(f"model.translation_radius: must be positive or None, got {self.translation_radius}")
        require_non_negative(self, "translation_weight", "rotation_weight")

    @property
    def image_size(self) -> tuple[int, int]:
        """(height, width) of the network input."""
        return self.image_height, self.image_width


@dataclass(frozen=True)
class AugmentConfig:
    """Training-time image augmentation (colour jitter, then random resized crop)."""

    brightness: float = 0.3
    """Brightness factor drawn from U[1 - b, 1 + b]; 0 disables."""
    contrast: float = 0.3
    """Contrast factor drawn from U[1 - c, 1 + c]; 0 disables."""
    saturation: float = 0.3
    """Saturation factor drawn from U[1 - s, 1 + s]; 0 disables."""
    hue: float = 0.05
    """Hue shift drawn from U[-h, h] (in turns, at most 0.5); 0 disables."""
    crop_scale: tuple[float, float] = (1.0, 1.0)
    """Range of the crop's area as a share of the image; (1, 1) keeps the whole image. A crop
    moves the principal point, so it adds label noise of up to the cropped margin."""
    crop_aspect: tuple[float, float] = (1.0, 1.0)
    """Range of the crop's aspect ratio relative to the image's (log-uniform)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "crop_scale", tuple(float(v) for v in self.crop_scale))
        object.__setattr__(self, "crop_aspect", tuple(float(v) for v in self.crop_aspect))
        require_non_negative(self, "brightness", "contrast", "saturation", "hue")
        if self.hue > 0.5:
            raise ValueError(f"augment.hue: must be at most 0.5, got {self.hue}")
        for name in ("brightness", "contrast", "saturation"):
            if getattr(self, name) >= 1:
                raise ValueError(f"augment.{name}: must be below 1, got {getattr(self, name)}")
        low, high = _pair(self, "crop_scale")
        if not 0 < low <= high <= 1:
            raise ValueError(f"augment.crop_scale: need 0 < low <= high <= 1, got {self.crop_scale}")
        low, high = _pair(self, "crop_aspect")
        if not 0 < low <= high:
            raise ValueError(f"augment.crop_aspect: need 0 < low <= high, got {self.crop_aspect}")

    @property
    def crops(self) -> bool:
        """Whether any crop is drawn."""
        return self.crop_scale != (1.0, 1.0) or self.crop_aspect != (1.0, 1.0)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, real/synthetic mixing and bookkeeping of a training run."""

    epochs: int = 100
    """Passes over the data; one epoch is steps_per_epoch mini-batches."""
    batch_size: int = 16
    """Images per mini-batch."""
    steps_per_epoch: int | None = None
    """Mini-batches per epoch; None: ceil((real + synthetic frames) / batch_size)."""
    lr: float = 1e-3
    """Adam learning rate at the start."""
    lr_final: float = 1e-4
    """Learning rate at the last step (cosine decay from lr over all epochs)."""
    weight_decay: float = 0.0
    """AdamW decoupled weight decay."""
    grad_clip: float | None = 10.0
    """Clip the gradient's global norm to this; None: no clipping."""
    real_probability: float | None = None
    """Mixing (LENS sec. 3.5): each batch element is real with this probability, else synthetic.
    None: proportional to the two set sizes (a uniform draw over their union)."""
    fixed_ratio: bool = False
    """True: every batch holds exactly round(real_probability * batch_size) real images."""
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    """Image augmentation."""
    max_seconds: float | None = None
    """End the run after the first epoch that brings the training time (all epochs, across
    resumes) to this many seconds, then evaluate and checkpoint as after the last epoch."""
    batchnorm_images: int = 1024
    """Before every evaluation and the final checkpoint, BatchNorm statistics are recomputed over
    this many training images, drawn like a training epoch without augmentation (0: keep the
    running averages, which lag far behind on short runs)."""
    seed: int = 0
    """Seed of initialisation, batch mixing and augmentation (per epoch, so resume is exact)."""
    checkpoint_every: int = 1
    """Epochs between checkpoints (0: only at the end)."""
    eval_every: int = 0
    """Epochs between evaluations on the real scene's test split (0: only at the end)."""
    eval_split: str = "test"
    """Split of the real scene evaluated ("val" or "test"); skipped when it has no frames."""
    workers: int = 0
    """DataLoader worker processes (0: load images in the training process)."""

    def __post_init__(self) -> None:
        require_positive(self, "epochs", "batch_size", "lr", "lr_final")
        require_non_negative(self, "weight_decay", "checkpoint_every", "eval_every", "workers", "batchnorm_images")
        if self.steps_per_epoch is not None and self.steps_per_epoch <= 0:
            raise ValueError(f"train.steps_per_epoch: must be positive or None, got {self.steps_per_epoch}")
        if self.max_seconds is not None and not self.max_seconds > 0:
            raise ValueError(f"train.max_seconds: must be positive or None, got {self.max_seconds}")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ValueError(f"train.grad_clip: must be positive or None, got {self.grad_clip}")
        if self.real_probability is not None and not 0 <= self.real_probability <= 1:
            raise ValueError(f"train.real_probability: must be in [0, 1] or None, got {self.real_probability}")
        if self.eval_split not in ("val", "test"):
            raise ValueError(f"train.eval_split: expected 'val' or 'test', got {self.eval_split!r}")
        if isinstance(self.augment, dict):
            object.__setattr__(self, "augment", build_section(AugmentConfig, self.augment, "train.augment"))


@dataclass(frozen=True)
class RegressConfig:
    """Everything needed to rebuild and train a CoordiNet."""

    model: CoordiNetConfig = dataclasses.field(default_factory=CoordiNetConfig)
    """The network."""
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    """The training run."""
    preset: str = "custom"
    """Name of the preset this config started from (informational)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RegressConfig:
        """Inverse of `to_dict`; unknown keys raise ValueError naming them."""
        if not isinstance(data, dict):
            raise ValueError(f"config: expected an object, got {type(data).__name__}")
        unknown = sorted(set(data) - {"model", "train", "preset"})
        if unknown:
            raise ValueError(f"config: unknown key(s) {unknown}")
        return cls(
            model=build_section(CoordiNetConfig, data.get("model", {}), "model"),
            train=build_section(TrainConfig, data.get("train", {}), "train"),
            preset=str(data.get("preset", "custom")),
        )

    def replace(self, model: dict[str, Any] | None = None, train: dict[str, Any] | None = None) -> RegressConfig:
        """A copy with some fields of `model` and / or `train` changed, e.g. `replace(train={"epochs": 5})`."""
        return RegressConfig(
            model=dataclasses.replace(self.model, **(model or {})),
            train=dataclasses.replace(self.train, **(train or {})),
            preset=self.preset,
        )


def regress_preset(name: str) -> RegressConfig:
    """The named preset: "paper" (EfficientNet-b3, 240x320) or "cpu" (ImageNet MobileNetV2, 60x80)."""
    if name == "paper":
        return RegressConfig(preset="paper")
    if name == "cpu":
        return RegressConfig(
            model=CoordiNetConfig(
                backbone="mobilenet_v2", pretrained=True, image_height=60, image_width=80, head_channels=(128, 128)
            ),
            train=TrainConfig(epochs=30, batch_size=16, lr=2e-3, lr_final=1e-4),
            preset="cpu",
        )
    raise ValueError(f"preset: unknown preset {name!r}, expected one of {PRESETS}")


def backbone_overrides(base: CoordiNetConfig, backbone: str | None, pretrained: bool | None) -> dict[str, Any]:
    """CoordiNetConfig fields for a backbone and / or pretrained override of `base`.

    pretrained None: another backbone keeps the base's choice where it has ImageNet weights and
    starts from random weights where it has none (so `--backbone mobilenet_v3_small` on the cpu
    preset works); an explicit True for a backbone without weights is the config's ValueError.
    """
    fields: dict[str, Any] = {}
    if backbone is not None:
        fields["backbone"] = backbone
    name = backbone or base.backbone
    fields["pretrained"] = pretrained if pretrained is not None else base.pretrained and name in PRETRAINED_WEIGHTS
    return fields


def parse_image_size(text: str) -> tuple[int, int]:
    """"HxW" (e.g. "120x160") -> (height, width); ValueError naming the problem."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise ValueError(f"image size: expected HEIGHTxWIDTH such as 120x160, got {text!r}")
    height, width = (int(p) for p in parts)
    if height <= 0 or width <= 0:
        raise ValueError(f"image size: height and width must be positive, got {text!r}")
    return height, width



def _pair(obj: Any, name: str) -> tuple[float, float]:
    value = getattr(obj, name)
    if len(value) != 2 or not all(math.isfinite(v) for v in value):
        raise ValueError(f"{type(obj).__name__}.{name}: expected two finite numbers, got {value}")
    return value
