"""A contact sheet: a grid of images in one picture, for reports, demos and job artifacts."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image


def contact_sheet(images: Sequence[np.ndarray], columns: int = 8, gap: int = 2) -> np.ndarray:
    """Tile float (H, W, 3) images in [0, 1] row by row into one uint8 image.

    Images of other sizes are resized to the first one's size. The background is white.
    """
    if not images:
        raise ValueError("images: at least one image is needed")
    if columns < 1:
        raise ValueError(f"columns: must be at least 1, got {columns}")
    height, width = images[0].shape[:2]
    rows = -(-len(images) // columns)
    cols = min(columns, len(images))
    sheet = np.full((rows * height + (rows - 1) * gap, cols * width + (cols - 1) * gap, 3), 255, dtype=np.uint8)
    for k, image in enumerate(images):
        tile = to_uint8(image)
        if tile.shape[:2] != (height, width):
            tile = np.asarray(Image.fromarray(tile).resize((width, height), Image.BILINEAR))
        r, c = divmod(k, columns)
        top, left = r * (height + gap), c * (width + gap)
        sheet[top : top + height, left : left + width] = tile
    return sheet


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float [0, 1] or uint8 (H, W, 3) -> uint8 (H, W, 3)."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image[..., :3]
    return (np.clip(image[..., :3], 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def save_png(image: np.ndarray, path: str | Path) -> Path:
    """Write a float [0, 1] or uint8 (H, W, 3) image as PNG, creating the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(to_uint8(image)).save(path)
    return path
