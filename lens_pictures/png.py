"""The one PNG encoder: float [0, 1] or uint8 (H, W, 3) images and matplotlib figures as PNG bytes or files.

    png_bytes(rgb)                      # (H, W, 3) in [0, 1] -> 8-bit PNG bytes
    save_png(rgb, "out/view.png")       # the same, written (the folder created)
    figure_png(figure, "plots/a.png")   # a matplotlib Figure on the Agg canvas
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float [0, 1] or uint8 (H, W, 3) -> uint8 (H, W, 3); floats are clipped and rounded half up (0.5/255 -> 1)."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image[..., :3]
    return (np.clip(image[..., :3], 0.0, 1.0) * 255 + 0.5).astype(np.uint8)


def png_bytes(image: np.ndarray) -> bytes:
    """8-bit PNG of a float [0, 1] or uint8 (H, W, 3) image (`to_uint8`'s rounding)."""
    buffer = io.BytesIO()
    Image.fromarray(to_uint8(image)).save(buffer, format="PNG")
    return buffer.getvalue()


def save_png(image: np.ndarray, path: str | Path) -> Path:
    """Write a float [0, 1] or uint8 (H, W, 3) image as PNG at `path`, creating the folder; returns the path."""
    return _write(png_bytes(image), path)


def figure_png(figure: Figure, path: str | Path | None = None) -> bytes:
    """The PNG bytes of `figure` (drawn on matplotlib's Agg canvas), also written to `path` (its folder created)
    when one is given."""
    if not isinstance(figure.canvas, FigureCanvasAgg):
        FigureCanvasAgg(figure)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    png = buffer.getvalue()
    if path is not None:
        _write(png, path)
    return png


def _write(png: bytes, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(png)
    return path
