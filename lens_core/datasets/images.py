"""Lazily loaded scene images. Every source returns float32 (H, W, 3) RGB in [0, 1]."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
from PIL import Image


class ImageSource(Protocol):
    """A sequence of images, loaded on demand."""

    def __len__(self) -> int: ...

    def load(self, index: int) -> np.ndarray:
        """Image `index` as float32 (H, W, 3) in [0, 1]."""
        ...

    def select(self, indices: Sequence[int]) -> ImageSource:
        """A source over the given subset, in that order."""
        ...


def read_image_file(path: str | Path, background: float = 1.0) -> np.ndarray:
    """Read an image file to float32 (H, W, 3) in [0, 1]; alpha is composited over `background`."""
    with Image.open(path) as img:
        if img.mode in ("RGBA", "LA") or (img.mode == "P" and "transparency" in img.info):
            rgba = np.asarray(img.convert("RGBA"), dtype=np.float32) / 255.0
            return rgba[..., :3] * rgba[..., 3:] + background * (1.0 - rgba[..., 3:])
        return np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file, read from its header only."""
    with Image.open(path) as img:
        return img.size


class ImageFiles:
    """Images stored as files (PNG, JPEG, ...)."""

    def __init__(self, paths: Sequence[str | Path], background: float = 1.0) -> None:
        self.paths = tuple(Path(p) for p in paths)
        self.background = background

    def __len__(self) -> int:
        return len(self.paths)

    def load(self, index: int) -> np.ndarray:
        return read_image_file(self.paths[index], self.background)

    def select(self, indices: Sequence[int]) -> ImageFiles:
        return ImageFiles([self.paths[i] for i in indices], self.background)


class ImageArray:
    """Images held in one (N, H, W, 3) array (for example a tiny-NeRF `.npz`)."""

    def __init__(self, images: np.ndarray) -> None:
        images = np.asarray(images)
        if images.ndim != 4 or images.shape[-1] not in (3, 4):
            raise ValueError(f"images: expected shape (N, H, W, 3|4), got {images.shape}")
        self.images = images

    def __len__(self) -> int:
        return self.images.shape[0]

    def load(self, index: int) -> np.ndarray:
        img = self.images[index, ..., :3]
        if img.dtype == np.uint8:
            return img.astype(np.float32) / 255.0
        return np.clip(img.astype(np.float32), 0.0, 1.0)

    def select(self, indices: Sequence[int]) -> ImageArray:
        return ImageArray(self.images[np.asarray(indices, dtype=np.int64)])


class ImageFunction:
    """Images produced on demand by a function of the frame index (for example a renderer)."""

    def __init__(self, render: Callable[[int], np.ndarray], count: int, indices: Sequence[int] | None = None) -> None:
        self.render = render
        self.indices = tuple(range(count)) if indices is None else tuple(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def load(self, index: int) -> np.ndarray:
        return np.asarray(self.render(self.indices[index]), dtype=np.float32)

    def select(self, indices: Sequence[int]) -> ImageFunction:
        return ImageFunction(self.render, 0, [self.indices[i] for i in indices])
