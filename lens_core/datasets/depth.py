"""Per-frame depth maps, for scenes whose data has them (7-Scenes ships a Kinect depth frame per colour frame).

A depth map is (H, W) float32: z along the colour camera's optical axis in scene units, NaN where
the sensor gave no value, on the colour image's pixel grid. A sensor whose depth camera is not the
colour camera (the Kinect: an infrared camera 2.6 cm beside the RGB one, with another focal length)
is registered as each map loads: every depth pixel is lifted to 3D with the depth camera,
moved into the colour camera's frame and projected into its image; where several land on one
pixel the nearest wins. Maps then shrink by an integer factor, averaging the valid values of each
block (a block with none stays NaN), so that they stay aligned with images shrunk by the same factor.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from lens_core.cameras import Intrinsics
from lens_core.datasets.errors import SceneFormatError


@dataclass(frozen=True)
class DepthRegistration:
    """Where a depth sensor sits relative to the colour camera whose images the depth maps must align with."""

    depth_camera: Intrinsics
    """Pinhole model of the depth images, at their own size."""
    colour_camera: Intrinsics
    """Pinhole model of the colour images, at their native size (the registered map's grid)."""
    depth_to_colour: np.ndarray
    """(4, 4) rigid transform taking depth-camera coordinates to colour-camera coordinates (OpenCV axes)."""


def register_depth(depth: np.ndarray, registration: DepthRegistration) -> np.ndarray:
    """(Hd, Wd) depth-camera z -> (Hc, Wc) colour-camera z on the colour grid, NaN where no depth pixel lands."""
    d_cam, c_cam = registration.depth_camera, registration.colour_camera
    if depth.shape != (d_cam.height, d_cam.width):
        raise ValueError(f"depth map is {depth.shape[1]}x{depth.shape[0]}, the depth camera "
                         f"{d_cam.width}x{d_cam.height}")
    z = depth.reshape(-1).astype(np.float64)  # (P,)
    valid = np.isfinite(z) & (z > 0)
    points = d_cam.unproject(d_cam.pixel_centres()[valid]) * z[valid, None]  # (V, 3) depth camera
    moved = points @ registration.depth_to_colour[:3, :3].T + registration.depth_to_colour[:3, 3]  # (V, 3)
    in_front = moved[:, 2] > 0
    pixels = np.floor(c_cam.project(moved[in_front])).astype(np.int64)  # (M, 2) column, row
    z_colour = moved[in_front, 2]
    inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < c_cam.width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < c_cam.height)
    flat = pixels[inside, 1] * c_cam.width + pixels[inside, 0]
    out = np.full(c_cam.height * c_cam.width, np.inf)
    np.minimum.at(out, flat, z_colour[inside])  # the nearest surface wins a pixel
    out[np.isinf(out)] = np.nan
    return out.reshape(c_cam.height, c_cam.width).astype(np.float32)


class DepthFiles:
    """Depth maps stored as 16-bit PNGs of integer sensor units (7-Scenes: millimetres)."""

    def __init__(self, paths: Sequence[str | Path], units_per_scene_unit: float,
                 invalid: tuple[int, ...] = (0, 65535), downscale: int = 1,
                 registration: DepthRegistration | None = None) -> None:
        self.paths = tuple(Path(p) for p in paths)
        self.registration = registration
        self.units_per_scene_unit = float(units_per_scene_unit)
        self.invalid = tuple(int(v) for v in invalid)
        self.downscale = int(downscale)
        if self.downscale < 1:
            raise ValueError(f"downscale: must be a positive integer, got {downscale!r}")
        if not self.units_per_scene_unit > 0:
            raise ValueError(f"units_per_scene_unit: must be positive, got {units_per_scene_unit!r}")

    def __len__(self) -> int:
        return len(self.paths)

    def load(self, index: int) -> np.ndarray:
        """Frame `index`'s (H, W) depth in scene units, NaN where invalid, shrunk by `downscale`."""
        path = self.paths[index]
        try:
            with Image.open(path) as image:
                raw = np.asarray(image).astype(np.int64)  # (H, W) sensor units
        except (OSError, ValueError) as exc:
            raise SceneFormatError(path, f"depth map unreadable: {exc}") from None
        if raw.ndim != 2:
            raise SceneFormatError(path, f"depth map: expected one 16-bit channel, got shape {raw.shape}")
        depth = np.where(np.isin(raw, self.invalid), np.nan, raw / self.units_per_scene_unit).astype(np.float32)
        if self.registration is not None:
            try:
                depth = register_depth(depth, self.registration)
            except ValueError as exc:
                raise SceneFormatError(path, str(exc)) from None
        return shrink_depth(depth, self.downscale)

    def select(self, indices: Sequence[int]) -> DepthFiles:
        return DepthFiles([self.paths[i] for i in indices], self.units_per_scene_unit, self.invalid, self.downscale,
                          self.registration)

    def downscaled(self, factor: int) -> DepthFiles:
        """The same files, shrunk by `factor` more when they load."""
        return DepthFiles(self.paths, self.units_per_scene_unit, self.invalid, self.downscale * factor,
                          self.registration)


def shrink_depth(depth: np.ndarray, factor: int) -> np.ndarray:
    """(H, W) -> (H // factor, W // factor): the mean of each block's valid (finite) values, NaN when it has none."""
    if factor == 1:
        return depth
    h, w = depth.shape[0] // factor, depth.shape[1] // factor
    blocks = depth[: h * factor, : w * factor].reshape(h, factor, w, factor)  # (h, f, w, f)
    valid = np.isfinite(blocks)
    count = valid.sum(axis=(1, 3))  # (h, w)
    total = np.where(valid, blocks, 0.0).sum(axis=(1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan).astype(np.float32)
