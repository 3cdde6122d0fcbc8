"""The similarity transform between a scene's own coordinates and a NeRF's normalised ones.

x_nerf = (x_scene - centre) * scale. Lengths scale by `scale`; volume density (per unit
length) scales by 1 / scale, since the optical depth integral of sigma ds is unitless.
`metric_scale` (metres per scene unit, None when unknown) lets LENS distances and t_sigma
be given in metres (DESIGN.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SceneNormalization:
    """Scene coordinates <-> NeRF coordinates, plus the scene's metric scale."""

    centre: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Scene point mapped to the NeRF origin."""
    scale: float = 1.0
    """NeRF units per scene unit."""
    metric_scale: float | None = None
    """Metres per scene unit, or None when the scene is not metric."""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"normalization.scale: must be positive and finite, got {self.scale}")
        if self.metric_scale is not None and not (np.isfinite(self.metric_scale) and self.metric_scale > 0):
            raise ValueError(f"normalization.metric_scale: must be positive, got {self.metric_scale}")
        object.__setattr__(self, "centre", tuple(float(c) for c in self.centre))

    @classmethod
    def fit_cameras(
        cls, centres: np.ndarray, radius: float = 1.0, metric_scale: float | None = None
    ) -> SceneNormalization:
        """Centre the cameras and scale them into a sphere of `radius` NeRF units."""
        centres = np.asarray(centres, dtype=np.float64)  # (N, 3)
        mid = (centres.min(axis=0) + centres.max(axis=0)) / 2
        extent = float(np.max(np.linalg.norm(centres - mid, axis=-1)))
        return cls(tuple(mid), radius / max(extent, 1e-9), metric_scale)

    def points_to_nerf(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) scene points -> NeRF points."""
        return (np.asarray(points, dtype=np.float64) - np.asarray(self.centre)) * self.scale

    def points_from_nerf(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) NeRF points -> scene points."""
        return np.asarray(points, dtype=np.float64) / self.scale + np.asarray(self.centre)

    def poses_to_nerf(self, c2w: np.ndarray) -> np.ndarray:
        """(..., 4, 4) camera-to-world in scene coordinates -> NeRF coordinates (rotation kept)."""
        out = np.array(c2w, dtype=np.float64, copy=True)
        out[..., :3, 3] = self.points_to_nerf(out[..., :3, 3])
        return out

    def poses_from_nerf(self, c2w: np.ndarray) -> np.ndarray:
        """(..., 4, 4) camera-to-world in NeRF coordinates -> scene coordinates."""
        out = np.array(c2w, dtype=np.float64, copy=True)
        out[..., :3, 3] = self.points_from_nerf(out[..., :3, 3])
        return out

    def density_from_nerf(self, sigma_nerf: np.ndarray) -> np.ndarray:
        """Density per NeRF unit -> density per scene unit: sigma_scene = sigma_nerf * scale."""
        return np.asarray(sigma_nerf) * self.scale

    def metres_to_scene(self, length_m: float) -> float:
        """A length in metres -> scene units (identity when the scale is unknown)."""
        return length_m if self.metric_scale is None else length_m / self.metric_scale

    def density_metric_to_scene(self, sigma_per_metre: float) -> float:
        """Density per metre -> per scene unit: sigma_scene = sigma_m * metric_scale."""
        return sigma_per_metre if self.metric_scale is None else sigma_per_metre * self.metric_scale

    def to_dict(self) -> dict:
        return {"centre": list(self.centre), "scale": self.scale, "metric_scale": self.metric_scale}

    @classmethod
    def from_dict(cls, data: dict) -> SceneNormalization:
        return cls(tuple(data["centre"]), float(data["scale"]), data.get("metric_scale"))
