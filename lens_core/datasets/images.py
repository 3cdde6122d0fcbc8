"""Lazily loaded scene images. Every source returns float32 (H, W, 3) RGB in [0, 1]."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
from PIL import Image

from lens_core.datasets.errors import SceneError


class ImageSource(Protocol):
    """A sequence of images, loaded on demand."""

    def __len__(self) -> int: ...

    def load(self, index: int) -> np.ndarray:
        """Image `index` as float32 (H, W, 3) in [0, 1]."""
        ...

    def select(self, indices: Sequence[int]) -> ImageSource:
        """A source over the given subset, in that order."""
        ...


class SceneImageError(SceneError):
    """An image file of a scene cannot be read (missing, truncated, not an image). Names the file."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: cannot read image: {problem}")


def downscaled_size(width: int, height: int, factor: int) -> tuple[int, int]:
    """(width, height) of an image shrunk by an integer `factor`, rounded to the nearest pixel (at least 1)."""
    return max(1, round(width / factor)), max(1, round(height / factor))


def read_image_file(path: str | Path, background: float = 1.0, downscale: int = 1) -> np.ndarray:
    """Read an image file to float32 (H, W, 3) in [0, 1]; alpha is composited over `background`.

    `downscale` > 1 shrinks it to `downscaled_size` with a box filter (the mean of each source area).
    A file that is missing, truncated or not an image raises SceneImageError naming it.
    """
    try:
        with Image.open(path) as img:
            if downscale > 1:
                img = img.resize(downscaled_size(*img.size, downscale), Image.Resampling.BOX)
            if img.mode in ("RGBA", "LA") or (img.mode == "P" and "transparency" in img.info):
                rgba = np.asarray(img.convert("RGBA"), dtype=np.float32) / 255.0
                return rgba[..., :3] * rgba[..., 3:] + background * (1.0 - rgba[..., 3:])
            return np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    except FileNotFoundError:
        raise SceneImageError(path, "file missing") from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise SceneImageError(path, str(exc) or type(exc).__name__) from None


def check_image_file(path: str | Path) -> None:
    """Decode every pixel of an image file; SceneImageError names the file when it is truncated or unreadable."""
    try:
        with Image.open(path) as img:
            img.load()
    except FileNotFoundError:
        raise SceneImageError(path, "file missing") from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        raise SceneImageError(path, str(exc) or type(exc).__name__) from None


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file, read from its header only."""
    with Image.open(path) as img:
        return img.size


class ImageFiles:
    """Images stored as files (PNG, JPEG, ...), optionally shrunk by an integer factor as they load."""

    def __init__(self, paths: Sequence[str | Path], background: float = 1.0, downscale: int = 1) -> None:
        self.paths = tuple(Path(p) for p in paths)
        self.background = background
        self.downscale = int(downscale)
        if self.downscale < 1:
            raise ValueError(f"downscale: must be a positive integer, got {downscale!r}")

    def __len__(self) -> int:
        return len(self.paths)

    def load(self, index: int) -> np.ndarray:
        return read_image_file(self.paths[index], self.background, self.downscale)

    def select(self, indices: Sequence[int]) -> ImageFiles:
        return ImageFiles([self.paths[i] for i in indices], self.background, self.downscale)

    def downscaled(self, factor: int) -> ImageFiles:
        """The same files, shrunk by `factor` more when they load."""
        return ImageFiles(self.paths, self.background, self.downscale * factor)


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


class DownscaledImages:
    """Any image source, shrunk by an integer factor with a box filter as each image loads."""

    def __init__(self, source: ImageSource, factor: int) -> None:
        self.source = source
        self.factor = int(factor)

    def __len__(self) -> int:
        return len(self.source)

    def load(self, index: int) -> np.ndarray:
        image = self.source.load(index)  # (H, W, 3)
        size = downscaled_size(image.shape[1], image.shape[0], self.factor)
        channels = [
            np.asarray(Image.fromarray(np.ascontiguousarray(image[..., c], dtype=np.float32), mode="F").resize(
                size, Image.Resampling.BOX
            ))
            for c in range(image.shape[2])
        ]
        return np.clip(np.stack(channels, axis=-1), 0.0, 1.0).astype(np.float32)  # (h, w, 3)

    def select(self, indices: Sequence[int]) -> DownscaledImages:
        return DownscaledImages(self.source.select(indices), self.factor)


def downscale_images(source: ImageSource, factor: int) -> ImageSource:
    """`source` shrunk by `factor` as it loads: files are resized while decoding, other sources after."""
    if isinstance(source, ImageFiles):
        return source.downscaled(factor)
    return DownscaledImages(source, factor)
