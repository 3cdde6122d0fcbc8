"""Where a scene lives in NeRF space: the normalisation, the near/far bounds and the grid box.

The scene's cameras are centred and scaled into the unit sphere (SceneNormalization.
fit_cameras); near and far (scene units, from the config or from the size of the camera
set) are scaled with them. The occupancy grid's box covers every camera and every point
that a ray of any frame can reach before `far`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lens_core.cameras import Intrinsics, SceneNormalization, camera_rays
from lens_core.datasets import Scene

BOX_MARGIN = 0.05
"""The grid box is grown by this fraction of its size on every side."""


@dataclass(frozen=True)
class SceneBounds:
    """The normalisation and sampling bounds of a NeRF model of one scene."""

    normalization: SceneNormalization
    """Scene coordinates <-> NeRF coordinates (recorded in every checkpoint)."""
    near: float
    """Near bound, NeRF units."""
    far: float
    """Far bound, NeRF units."""
    aabb: tuple[float, float, float, float, float, float]
    """Occupancy grid box (xmin, ymin, zmin, xmax, ymax, zmax), NeRF units."""

    def __post_init__(self) -> None:
        if not 0 <= self.near < self.far:
            raise ValueError(f"bounds.near/far: need 0 <= near < far, got {self.near}, {self.far}")

    def to_dict(self) -> dict:
        return {
            "normalization": self.normalization.to_dict(), "near": self.near, "far": self.far, "aabb": list(self.aabb)
        }

    @classmethod
    def from_dict(cls, data: dict) -> SceneBounds:
        return cls(
            normalization=SceneNormalization.from_dict(data["normalization"]),
            near=float(data["near"]),
            far=float(data["far"]),
            aabb=tuple(float(v) for v in data["aabb"]),  # type: ignore[arg-type]
        )


def scene_size(scene: Scene) -> float:
    """Largest edge of the camera centres' bounding box, in scene units."""
    centres = scene.camera_centres
    return float(np.max(centres.max(axis=0) - centres.min(axis=0)))


def fit_scene_bounds(scene: Scene, near: float | None = None, far: float | None = None) -> SceneBounds:
    """Bounds of `scene` from its training cameras; near/far in scene units (None: defaults).

    Defaults: near = 1% and far = 200% of the scene size (`scene_size`, at least 1 unit
    when the cameras nearly coincide).
    """
    train = scene.indices("train")
    if len(train) == 0:
        raise ValueError(f"scene {scene.name!r}: no training frames to fit NeRF bounds to")
    size = max(scene_size(scene.select(train)), 1.0 if near is None or far is None else 0.0)
    near = 0.01 * size if near is None else float(near)
    far = 2.0 * size if far is None else float(far)
    if not 0 <= near < far:
        raise ValueError(f"near/far: need 0 <= near < far, got {near}, {far}")
    normalization = SceneNormalization.fit_cameras(scene.camera_centres[train], radius=1.0,
                                                   metric_scale=scene.metric_scale)
    reach = frustum_points(scene.poses, scene.intrinsics, far)  # (M, 3) scene units
    points = normalization.points_to_nerf(np.concatenate([reach, scene.camera_centres]))
    low, high = points.min(axis=0), points.max(axis=0)
    pad = BOX_MARGIN * (high - low).max()
    aabb = tuple(float(v) for v in np.concatenate([low - pad, high + pad]))
    return SceneBounds(normalization, near * normalization.scale, far * normalization.scale, aabb)  # type: ignore[arg-type]


def frustum_points(poses: np.ndarray, intrinsics: tuple[Intrinsics, ...], distance: float) -> np.ndarray:
    """Points at `distance` along the rays through the corners, edge midpoints and centre of each frame."""
    points = []
    for c2w, camera in zip(poses, intrinsics, strict=True):
        u = np.array([0.0, camera.width / 2, camera.width])
        v = np.array([0.0, camera.height / 2, camera.height])
        pixels = np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)  # (9, 2)
        rays = camera_rays(c2w, camera, pixels)
        points.append(rays.origins + distance * rays.directions)
    return np.concatenate(points)
