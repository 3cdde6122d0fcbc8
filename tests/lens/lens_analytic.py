"""Analytic density fields and random camera rigs for the LENS tests (spheres and boxes of known density)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lens_core.cameras import make_pose, quaternion_to_matrix

INSIDE_DENSITY = 50.0
"""Density of matter in the analytic fields, per scene unit (well above the test thresholds)."""


@dataclass(frozen=True, eq=False)
class AnalyticField:
    """Spheres and axis-aligned boxes of density INSIDE_DENSITY in empty space."""

    sphere_centres: np.ndarray
    """(S, 3)."""
    sphere_radii: np.ndarray
    """(S,)."""
    box_lows: np.ndarray
    """(K, 3) lower corners."""
    box_highs: np.ndarray
    """(K, 3) upper corners."""

    def sigma_fn(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N,) density: INSIDE_DENSITY where distance() == 0, else 0."""
        return np.where(self.distance(points) <= 0.0, INSIDE_DENSITY, 0.0)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N,) Euclidean distance to the union of the shapes (0 inside)."""
        points = np.asarray(points, dtype=np.float64)
        out = np.full(points.shape[0], np.inf)
        for centre, radius in zip(self.sphere_centres, self.sphere_radii, strict=True):
            out = np.minimum(out, np.maximum(np.linalg.norm(points - centre, axis=1) - radius, 0.0))
        for low, high in zip(self.box_lows, self.box_highs, strict=True):
            outside = np.maximum(np.maximum(low - points, points - high), 0.0)  # (N, 3)
            out = np.minimum(out, np.linalg.norm(outside, axis=1))
        return out


def empty_field() -> AnalyticField:
    return AnalyticField(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))


def random_rotations(rng: np.random.Generator, count: int) -> np.ndarray:
    """(count, 3, 3) rotations from normalised Gaussian quaternions (uniform on SO(3))."""
    return quaternion_to_matrix(rng.normal(size=(count, 4)))


def random_poses(rng: np.random.Generator, centres: np.ndarray) -> np.ndarray:
    return make_pose(random_rotations(rng, len(centres)), centres)


def min_distances(points: np.ndarray, others: np.ndarray, block: int = 20_000) -> np.ndarray:
    """Brute-force (N,) distance from each point to the nearest of `others` (inf when there are none)."""
    best = np.full(len(points), np.inf)
    for start in range(0, len(others), block):
        chunk = others[start:start + block]
        dist = np.linalg.norm(points[:, None, :] - chunk[None, :, :], axis=-1)  # (N, B)
        best = np.minimum(best, dist.min(axis=1))
    return best
