"""Rays through the pixels of a camera."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lens_core.cameras.intrinsics import Intrinsics


@dataclass(frozen=True)
class RayBundle:
    """A batch of rays in world coordinates."""

    origins: np.ndarray
    """(N, 3) ray origins (the camera centre)."""
    directions: np.ndarray
    """(N, 3) unit ray directions."""
    depth_scale: np.ndarray
    """(N,) cosine between each ray and the optical axis: depth along z = t * depth_scale."""
    pixels: np.ndarray
    """(N, 2) continuous pixel coordinates the rays pass through."""

    def __len__(self) -> int:
        return self.origins.shape[0]


def camera_rays(c2w: np.ndarray, intrinsics: Intrinsics, pixels: np.ndarray | None = None) -> RayBundle:
    """Rays of one OpenCV camera-to-world pose through `pixels`, (N, 2), or every pixel centre.

    Distortion, when present, is removed so that each ray passes through the scene point
    that the distorted pixel saw.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    if pixels is None:
        pixels = intrinsics.pixel_centres()  # (H*W, 2)
    dirs_cam = intrinsics.unproject(pixels)  # (N, 3), z = 1
    norms = np.linalg.norm(dirs_cam, axis=-1, keepdims=True)
    dirs_cam = dirs_cam / norms
    directions = dirs_cam @ c2w[:3, :3].T  # (N, 3)
    origins = np.broadcast_to(c2w[:3, 3], directions.shape).copy()
    pixels = np.asarray(pixels, dtype=np.float64)
    return RayBundle(origins=origins, directions=directions, depth_scale=dirs_cam[:, 2], pixels=pixels)
