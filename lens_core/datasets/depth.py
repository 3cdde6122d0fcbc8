"""Per-frame depth maps, for scenes whose data has them (7-Scenes ships a Kinect depth frame per colour frame).

A depth map is (H, W) float32: z along the camera's optical axis in scene units, NaN where the
sensor gave no value. Maps shrink by an integer factor as they load, averaging the valid values of
each block (a block with none stays NaN), so that they stay aligned with images shrunk by the same
factor.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from lens_core.datasets.errors import SceneFormatError


class DepthFiles:
    """Depth maps stored as 16-bit PNGs of integer sensor units (7-Scenes: millimetres)."""

    def __init__(self, paths: Sequence[str | Path], units_per_scene_unit: float,
                 invalid: tuple[int, ...] = (0, 65535), downscale: int = 1) -> None:
        self.paths = tuple(Path(p) for p in paths)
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
        return shrink_depth(depth, self.downscale)

    def select(self, indices: Sequence[int]) -> DepthFiles:
        return DepthFiles([self.paths[i] for i in indices], self.units_per_scene_unit, self.invalid, self.downscale)

    def downscaled(self, factor: int) -> DepthFiles:
        """The same files, shrunk by `factor` more when they load."""
        return DepthFiles(self.paths, self.units_per_scene_unit, self.invalid, self.downscale * factor)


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
