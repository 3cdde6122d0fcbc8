"""Configuration of the NeRF-W engine: one frozen dataclass per component, and the presets.

Presets:
- `paper`: kwea123/nerf_pl PhotoTourism defaults (D=8, W=256, skip at layer 4, N_a=48,
  N_tau=16, 64 coarse + 64 fine samples, beta_min=0.03, lambda_u=0.01, Adam 5e-4, 1024
  rays per batch). Faithful, and slow on a CPU (about 290 train rays/s on 2 cores).
- `fast` (alias `cpu`): the same NeRF-W heads (appearance N_a=48, transient N_tau=16) on a
  multiresolution hash-grid position encoding (Instant-NGP) with a one-layer 64-wide trunk,
  one field, sampled by marching through an occupancy grid with empty-space skipping and
  early ray termination; Adam 1e-2. Sized for CPUs, which take a few hundred steps a minute
  where a GPU takes thousands: the grid is refreshed every 8 steps with a short memory (decay
  0.5), and each step evaluates about 2^15 samples (nerfacc's dynamic batch: few rays while
  the grid is still full, more once empty space is skipped). The field does not start
  transparent (density_bias 0): on the indoor toy world a transparent start (-3) halved the
  marched samples but fell from 18.3 to 11.6 dB held-out PSNR at 150 steps. Its beta_min is 0.1,
  not nerf_pl's 0.03: the NeRF-W loss e^2 / (2 beta^2) + log beta of a pixel with colour error e is
  least at beta = e, so at 0.03 every pixel that the young field misses by more than 8 levels of
  255 can be declared transient instead of fitted. At lr 1e-2 one tiny-lego seed in three did so
  and collapsed (12.6 dB after 400 steps, grid 79 % occupied); with 0.1 the three seeds reach
  24.7 / 22.6 / 24.1 dB, against 23.8 / 23.2 / 12.6 (bench/results/nerf_speed.json).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from lens_core.config_checks import build_section, require_non_negative, require_positive

PRESETS = ("paper", "fast", "cpu")

SamplingStrategy = Literal["hierarchical", "marching"]


@dataclass(frozen=True)
class FieldConfig:
    """Sizes of one NeRF-W field (nerf_pl `NeRF` module). The coarse field drops the embeddings."""

    depth: int = 8
    """D: number of Linear+ReLU layers in the position trunk (nerf_pl xyz_encoding_1..D)."""
    width: int = 256
    """W: width of the position trunk."""
    skips: tuple[int, ...] = (4,)
    """0-based trunk layer indices whose input is cat([encoded position, h])."""
    position_frequencies: int = 10
    """Frequencies of the position encoding (3 + 6 N channels)."""
    direction_frequencies: int = 4
    """Frequencies of the direction encoding (3 + 6 N channels)."""
    position_encoding: Literal["frequency", "hash"] = "frequency"
    """"frequency": NeRF's gamma(x) (nerf_pl layout, needed to import nerf_pl weights);
    "hash": Instant-NGP's multiresolution hash grid over the scene box (fast convergence)."""
    hash_levels: int = 16
    """Hash grid: resolution levels L."""
    hash_features: int = 2
    """Hash grid: features per level F."""
    hash_log2_table: int = 17
    """Hash grid: log2 of the entries per level T."""
    hash_base_resolution: int = 16
    """Hash grid: coarsest resolution N_min."""
    hash_max_resolution: int = 512
    """Hash grid: finest resolution N_max."""
    colour_width: int = 128
    """Width of the direction/appearance layer before the static colour (nerf_pl W // 2)."""
    transient_depth: int = 4
    """Linear+ReLU layers of the transient head (nerf_pl: 4)."""
    transient_width: int = 128
    """Width of the transient head (nerf_pl W // 2)."""
    appearance_dim: int = 48
    """N_a: appearance embedding size fed to the colour head; 0 disables appearance."""
    transient_dim: int = 16
    """N_tau: transient embedding size; 0 disables the transient head (NeRF-A)."""
    density_bias: float = 0.0
    """Added to the static density head's output before the softplus (not a weight, so nerf_pl
    checkpoints load unchanged). Negative values start the field transparent: Instant-NGP and
    nerfacc start at an opacity of about 0.002 per marching step, so free space falls out of the
    occupancy grid within its first updates instead of being marched as fog."""
    beta_min: float = 0.03
    """Minimum uncertainty, added to the composited beta (NeRF-W eq. 11, nerf_pl). A pixel whose
    colour error is below it gains nothing from being explained as transient."""

    def __post_init__(self) -> None:
        require_positive(self, "depth", "width", "colour_width", "transient_depth", "transient_width")
        require_non_negative(self, "position_frequencies", "direction_frequencies", "appearance_dim", "transient_dim")
        require_positive(self, "hash_levels", "hash_features", "hash_log2_table", "hash_base_resolution",
                          "hash_max_resolution")
        if self.position_encoding not in ("frequency", "hash"):
            raise ValueError(f"field.position_encoding: expected 'frequency' or 'hash', got {self.position_encoding!r}")
        object.__setattr__(self, "skips", tuple(int(s) for s in self.skips))
        bad = [k for k in self.skips if not 0 < k < self.depth]
        if bad:
            raise ValueError(f"field.skips: indices {bad} must lie in 1..depth-1 = 1..{self.depth - 1}")
        if self.beta_min <= 0:
            raise ValueError(f"field.beta_min: must be positive, got {self.beta_min}")


@dataclass(frozen=True)
class SamplingConfig:
    """Where along each ray the fields are queried."""

    strategy: SamplingStrategy = "hierarchical"
    """"hierarchical": coarse stratified + fine importance samples (NeRF / NeRF-W), two fields;
    "marching": fixed steps through the occupancy grid, one field (the fast path)."""
    coarse_samples: int = 64
    """N_c: stratified samples per ray for the coarse field (hierarchical)."""
    fine_samples: int = 64
    """N_f: importance samples per ray added for the fine field (hierarchical)."""
    perturb: bool = True
    """Jitter sample positions during training (never while rendering)."""
    last_delta: float = 1e2
    """Length given to the last sample interval of a ray (nerf_pl: 1e2, standing in for infinity)."""
    march_steps: int = 512
    """Marching: the step size is the occupancy grid's diagonal divided by this."""
    march_block: int = 32
    """Marching: samples per ray evaluated between two early-termination checks."""
    early_stop_transmittance: float = 1e-3
    """Marching: a ray stops once its transmittance falls below this (early ray termination)."""

    def __post_init__(self) -> None:
        if self.strategy not in ("hierarchical", "marching"):
            raise ValueError(f"sampling.strategy: expected 'hierarchical' or 'marching', got {self.strategy!r}")
        require_positive(self, "coarse_samples", "march_steps", "march_block", "last_delta")
        require_non_negative(self, "fine_samples")
        if self.strategy == "hierarchical" and self.coarse_samples < 3 and self.fine_samples > 0:
            raise ValueError("sampling.coarse_samples: importance sampling needs at least 3 coarse samples")
        if not 0 <= self.early_stop_transmittance < 1:
            raise ValueError(
                f"sampling.early_stop_transmittance: must be in [0, 1), got {self.early_stop_transmittance}"
            )


@dataclass(frozen=True)
class OccupancyConfig:
    """The occupancy grid used for empty-space skipping (nerfacc-like)."""

    enabled: bool = False
    """Use the grid (required by the marching strategy; optional mask for hierarchical)."""
    resolution: int = 64
    """Cells per axis of the cubic grid."""
    threshold: float = 0.01
    """A cell is occupied when its opacity over one marching step, 1 - exp(-sigma dt), exceeds
    this (or the grid's mean, when smaller)."""
    ema_decay: float = 0.95
    """Per-update decay of the running density estimate of each cell."""
    update_every: int = 16
    """Training iterations between grid updates."""
    warmup_updates: int = 16
    """The first updates query every cell; later ones a random quarter plus the occupied cells."""

    def __post_init__(self) -> None:
        require_positive(self, "resolution", "update_every")
        require_non_negative(self, "warmup_updates")
        if not 0 < self.threshold < 1:
            raise ValueError(f"occupancy.threshold: must be in (0, 1), got {self.threshold}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"occupancy.ema_decay: must be in [0, 1), got {self.ema_decay}")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation, data and bookkeeping of a training run."""

    iterations: int = 300_000
    """Optimiser steps: the budget of a run (the learning-rate schedule follows them)."""
    max_seconds: float | None = None
    """Upper bound on wall time (training steps only): stop early even if iterations remain. Only a
    safety limit: the schedule does not follow it, and on a loaded machine it cuts the run short."""
    batch_rays: int = 1024
    """Rays per optimiser step, drawn uniformly from all training pixels (the first step's
    count when target_samples is set)."""
    target_samples: int | None = None
    """Dynamic batch (nerfacc): after each step the ray count is rescaled so that a step
    evaluates about this many field samples, within [min_batch_rays, max_batch_rays]. Early
    on, while the occupancy grid is still full, batches are small and steps many; once empty
    space is skipped, batches grow. None: always batch_rays."""
    min_batch_rays: int = 128
    """Least rays per step under target_samples."""
    max_batch_rays: int = 8192
    """Most rays per step under target_samples."""
    lr: float = 5e-4
    """Adam learning rate at the start."""
    lr_final: float = 5e-5
    """Learning rate at the last iteration (cosine decay from lr over the iterations)."""
    adam_eps: float = 1e-8
    """Adam epsilon (Instant-NGP uses 1e-15 for its hash tables)."""
    lambda_u: float = 0.01
    """Weight of the transient density regulariser (NeRF-W eq. 13)."""
    lambda_distortion: float = 0.0
    """Weight of mip-NeRF 360's distortion loss (eq. 15) on distances normalised by `far`; 0 disables it (NeRF-W
    has none)."""
    lambda_depth: float = 0.0
    """Weight of a depth term for scenes with depth maps (7-Scenes' Kinect frames): the mean over rays with a
    measurement of |rendered depth - measured distance| / far. 0 disables it (NeRF-W has none); a scene without
    depth maps and a positive weight is an error."""
    seed: int = 0
    """Seed of initialisation, ray batches and jitter."""
    deterministic: bool = True
    """On a CPU, train with torch's deterministic algorithms, so that a seeded run ends with the same weights on a
    loaded machine as on a quiet one (lens_core.nerf.train.deterministic_algorithms; no measurable cost there)."""
    near: float | None = None
    """Near bound in scene units; None: 1% of the scene size (largest camera-box edge, at least 1)."""
    far: float | None = None
    """Far bound in scene units; None: twice the scene size."""
    downscale: int = 1
    """Train on images shrunk by this integer factor (intrinsics follow)."""
    checkpoint_every: int = 1000
    """Iterations between checkpoints (0: only at the end)."""
    eval_every: int = 0
    """Iterations between held-out PSNR evaluations (0: only at the end)."""
    eval_views: int = 4
    """At most this many test (or val) views are rendered for the evaluation PSNR."""
    chunk_rays: int = 4096
    """Rays per forward pass while evaluating."""

    def __post_init__(self) -> None:
        require_positive(self, "iterations", "batch_rays", "lr", "lr_final", "downscale", "chunk_rays",
                         "min_batch_rays", "max_batch_rays")
        if self.target_samples is not None and self.target_samples <= 0:
            raise ValueError(f"train.target_samples: must be positive or None, got {self.target_samples}")
        if self.min_batch_rays > self.max_batch_rays:
            raise ValueError(f"train.min_batch_rays: {self.min_batch_rays} exceeds max_batch_rays = "
                             f"{self.max_batch_rays}")
        require_non_negative(self, "lambda_u", "lambda_distortion", "lambda_depth", "checkpoint_every", "eval_every",
                             "eval_views")
        if self.near is not None and self.far is not None and not 0 <= self.near < self.far:
            raise ValueError(f"train.near/far: need 0 <= near < far, got {self.near}, {self.far}")
        if self.max_seconds is not None and self.max_seconds <= 0:
            raise ValueError(f"train.max_seconds: must be positive, got {self.max_seconds}")


@dataclass(frozen=True)
class NerfConfig:
    """Everything needed to rebuild and train a NeRF-W model."""

    field: FieldConfig = dataclasses.field(default_factory=FieldConfig)
    """Sizes of the fine field; the coarse field (hierarchical only) has the same trunk."""
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)
    """Ray sampling."""
    occupancy: OccupancyConfig = dataclasses.field(default_factory=OccupancyConfig)
    """Occupancy grid for empty-space skipping."""
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    """Training run settings."""
    autocast_bf16: bool = False
    """Evaluate the fields under bfloat16 autocast, in training and rendering (pays for wide MLPs
    on CPUs with AVX-512 BF16 and on GPUs); compositing stays float32."""
    preset: str = "custom"
    """Name of the preset this config started from (informational)."""

    def __post_init__(self) -> None:
        if self.sampling.strategy == "marching" and not self.occupancy.enabled:
            raise ValueError("sampling.strategy: 'marching' needs occupancy.enabled = True")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> NerfConfig:
        """Inverse of `to_dict`; unknown keys raise ValueError naming them."""
        parts = {"field": FieldConfig, "sampling": SamplingConfig, "occupancy": OccupancyConfig, "train": TrainConfig}
        unknown = sorted(set(data) - set(parts) - {"preset", "autocast_bf16"})
        if unknown:
            raise ValueError(f"config: unknown key(s) {unknown}")
        kwargs: dict[str, Any] = {
            "preset": str(data.get("preset", "custom")),
            "autocast_bf16": bool(data.get("autocast_bf16", False)),
        }
        for name, kind in parts.items():
            kwargs[name] = build_section(kind, data.get(name, {}), name)
        return cls(**kwargs)

    def replace(self, **sections: Any) -> NerfConfig:
        """A copy with whole sections replaced, e.g. `config.replace(train=...)`."""
        return dataclasses.replace(self, **sections)


def preset(name: str) -> NerfConfig:
    """The named preset: "paper", or "fast" (alias "cpu")."""
    if name == "paper":
        return NerfConfig(preset="paper")
    if name in ("fast", "cpu"):
        return NerfConfig(
            field=FieldConfig(
                depth=1, width=64, skips=(), colour_width=32, transient_depth=2, transient_width=32,
                position_encoding="hash", beta_min=0.1,
            ),
            sampling=SamplingConfig(strategy="marching", march_steps=256, march_block=16),
            occupancy=OccupancyConfig(enabled=True, resolution=64, threshold=0.01, ema_decay=0.5, update_every=8,
                                      warmup_updates=4),
            train=TrainConfig(batch_rays=512, target_samples=2**15, lr=1e-2, lr_final=1e-3, adam_eps=1e-15,
                              iterations=20_000),
            preset="fast",
        )
    raise ValueError(f"preset: unknown preset {name!r}, expected one of {PRESETS}")

