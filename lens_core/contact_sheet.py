"""A contact sheet: a grid of images in one picture, for reports, demos and job artifacts."""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np
from PIL import Image

from lens_pictures.png import png_bytes, to_uint8

MIN_TILE_WIDTH = 160
"""Contact sheets enlarge smaller images to at least this many pixels wide (16 renders of 40x30 made a
166x126 picture nobody could read)."""


def contact_sheet(
    images: Sequence[np.ndarray], columns: int = 8, gap: int = 2, min_tile_width: int = MIN_TILE_WIDTH
) -> np.ndarray:
    """Tile float (H, W, 3) images in [0, 1] row by row into one uint8 image.

    Images of other sizes are resized to the first one's size. A first image narrower than `min_tile_width`
    is enlarged by the smallest whole factor that reaches it, each pixel copied into a block (nearest
    neighbour), so the sheet shows the renders' own pixels, only bigger. The background is white.
    """
    if not images:
        raise ValueError("images: at least one image is needed")
    if columns < 1:
        raise ValueError(f"columns: must be at least 1, got {columns}")
    height, width = images[0].shape[:2]
    zoom = max(1, -(-min_tile_width // width))  # ceil(min_tile_width / width)
    rows = -(-len(images) // columns)
    cols = min(columns, len(images))
    tile_h, tile_w = height * zoom, width * zoom
    sheet = np.full((rows * tile_h + (rows - 1) * gap, cols * tile_w + (cols - 1) * gap, 3), 255, dtype=np.uint8)
    for k, image in enumerate(images):
        tile = to_uint8(image)
        if tile.shape[:2] != (height, width):
            tile = np.asarray(Image.fromarray(tile).resize((width, height), Image.BILINEAR))
        tile = tile.repeat(zoom, axis=0).repeat(zoom, axis=1)  # (tile_h, tile_w, 3)
        r, c = divmod(k, columns)
        top, left = r * (tile_h + gap), c * (tile_w + gap)
        sheet[top : top + tile_h, left : left + tile_w] = tile
    return sheet


def png_contact_sheet(pngs: Sequence[bytes], columns: int = 4, tile_width: int = 160, gap: int = 2) -> bytes:
    """A contact sheet of encoded images (PNG or JPEG bytes) as PNG bytes, each tile scaled to `tile_width`
    pixels wide (aspect kept), so a sheet of large renders stays small."""
    if not pngs:
        raise ValueError("pngs: at least one image is needed")
    if tile_width < 1:
        raise ValueError(f"tile_width: must be at least 1, got {tile_width}")
    tiles = []
    for data in pngs:
        with Image.open(io.BytesIO(data)) as image:
            rgb = image.convert("RGB")
        height = max(1, round(rgb.height * tile_width / rgb.width))
        tiles.append(np.asarray(rgb.resize((tile_width, height), Image.BILINEAR)))  # (h, tile_width, 3) uint8
    return png_bytes(contact_sheet(tiles, columns=columns, gap=gap, min_tile_width=1))
