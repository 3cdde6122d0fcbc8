"""The paper's outdoor and indoor settings (LENS sec. 4, DESIGN.md), with per-field overrides.

Outdoor (Cambridge): r_v = 128, t_sigma = 20 / m, E_max = 1 m, d_max = 8 m, d_sigma = 1 m,
r_0 = 1, sigma_r = 1, theta = 15 deg, 2D grid, n = 5x real. Indoor (7-Scenes): a 3D grid,
d_max = 0.5 m, d_sigma = 0.2 m, E_max = 0.2 m, theta = 20 deg, n = 10x real; the rest as
outdoor.

The threshold is given as an opacity over one voxel edge, alpha_t = 0.14: the paper's
t_sigma = 20 per metre on 7-Scenes at r_v = 128 (lambda_v = 7.4 mm on the redkitchen subset)
written in a form that means the same in any units (`lens_core.lens.volume`). Overriding
`density_threshold` alone switches back to the density form (t_sigma in the field's units).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from lens_core.lens.virtual_cameras import VirtualCameraConfig
from lens_core.lens.volume import DensityVolumeConfig

PRESET_NAMES = ("outdoor", "indoor")
PRESET_OPACITY = 0.14
"""alpha_t of both presets: 1 - exp(-20 / m x 7.41 mm) = 0.138 (t_sigma = 20 on the redkitchen grid)."""


class LensConfigError(ValueError):
    """An unknown preset or parameter, or a value of the wrong type; the message names it."""


@dataclass(frozen=True)
class LensConfig:
    """Everything LENS needs to go from a density field to virtual cameras."""

    volume: DensityVolumeConfig
    """Density volume sampling (sec. 3.2)."""
    cameras: VirtualCameraConfig
    """Virtual camera placement and orientation (sec. 3.3)."""
    preset: str = "custom"
    """The preset this started from."""


_PRESET_VALUES: dict[str, dict[str, Any]] = {
    "outdoor": {
        "resolution": 128, "density_threshold": 20.0, "opacity_threshold": PRESET_OPACITY, "box_margin": 1.0,
        "max_train_distance": 8.0,
        "min_density_distance": 1.0, "initial_ratio": 1.0, "ratio_step": 1.0, "rotation_range_deg": 15.0,
        "grid_dimensions": 2, "views_per_image": 5.0,
    },
    "indoor": {
        "resolution": 128, "density_threshold": 20.0, "opacity_threshold": PRESET_OPACITY, "box_margin": 0.2,
        "max_train_distance": 0.5,
        "min_density_distance": 0.2, "initial_ratio": 1.0, "ratio_step": 1.0, "rotation_range_deg": 20.0,
        "grid_dimensions": 3, "views_per_image": 10.0,
    },
}


def parameter_names() -> tuple[str, ...]:
    """Every parameter `lens_preset` accepts as an override."""
    return tuple(sorted(_defaults()))


def _defaults() -> dict[str, Any]:
    """Every parameter name with its default value."""
    return {f.name: f.default for cls in (DensityVolumeConfig, VirtualCameraConfig) for f in dataclasses.fields(cls)}


def lens_preset(name: str, **overrides: Any) -> LensConfig:
    """The paper's preset `name` ("outdoor" or "indoor") with any parameter overridden by keyword.

    A parameter both configs have (`box_margin`, E_max) is set in both.
    """
    if name not in _PRESET_VALUES:
        raise LensConfigError(f"preset: unknown preset {name!r}, expected one of {PRESET_NAMES}")
    unknown = sorted(set(overrides) - set(parameter_names()))
    if unknown:
        raise LensConfigError(f"unknown parameter(s) {unknown}; expected some of {list(parameter_names())}")
    values = {**_PRESET_VALUES[name], **overrides}
    if "density_threshold" in overrides and "opacity_threshold" not in overrides:
        values["opacity_threshold"] = None  # an explicit t_sigma is the density form
    volume_fields = {f.name for f in dataclasses.fields(DensityVolumeConfig)}
    camera_fields = {f.name for f in dataclasses.fields(VirtualCameraConfig)}
    return LensConfig(
        volume=DensityVolumeConfig(**{k: v for k, v in values.items() if k in volume_fields}),
        cameras=VirtualCameraConfig(**{k: v for k, v in values.items() if k in camera_fields}),
        preset=name,
    )


def parse_override(assignment: str) -> tuple[str, Any]:
    """`NAME=VALUE` text (a CLI `--set`) -> (name, value) typed like the parameter's default."""
    name, sep, text = assignment.partition("=")
    name, text = name.strip(), text.strip()
    if not sep or not name:
        raise LensConfigError(f"override {assignment!r}: expected NAME=VALUE")
    defaults = _defaults()
    if name not in defaults:
        raise LensConfigError(
            f"override {assignment!r}: unknown parameter {name!r}; expected one of {list(parameter_names())}"
        )
    default = defaults[name]
    if default is None and text.lower() == "none":
        return name, None
    try:
        if isinstance(default, bool):
            lowered = text.lower()
            if lowered not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(text)
            return name, lowered in ("true", "1", "yes")
        if isinstance(default, int):
            return name, int(text)
        return name, float(text)
    except ValueError:
        kind = {bool: "true or false", int: "an integer"}.get(type(default), "a number")
        raise LensConfigError(f"override {assignment!r}: {name} expects {kind}, got {text!r}") from None
