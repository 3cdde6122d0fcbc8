"""Scene readers and writers. `load_scene(path)` detects the format and returns a `Scene`.

One module per format; each has `FORMAT`, `detect(path) -> bool` and `read(path) -> Scene`.
A format whose datasets ship pre-shrunk copies of their images (LLFF, COLMAP and nerfstudio's
`images_2`, `images_4`, `images_8`) also has `read_downscaled(path, factor) -> Scene | None`,
which reads such a copy and answers None when there is none.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from lens_core.datasets.errors import SceneError, SceneFormatError, UnknownSceneFormatError
from lens_core.datasets.scene import SPLITS, Scene

# Detection order: the most specific layouts first.
READER_MODULES = (
    "lens_core.datasets.seven_scenes",
    "lens_core.datasets.cambridge",
    "lens_core.datasets.colmap",
    "lens_core.datasets.blender",
    "lens_core.datasets.nerfstudio",
    "lens_core.datasets.llff",
    "lens_core.datasets.tiny_nerf",
)


def _readers():
    return [importlib.import_module(name) for name in READER_MODULES]


def supported_formats() -> list[str]:
    """Names of the formats `load_scene` reads."""
    return [reader.FORMAT for reader in _readers()]


def detect_format(path: str | Path) -> str:
    """The format name of the scene at `path`, or UnknownSceneFormatError."""
    return _reader_for(Path(path)).FORMAT


def _reader_for(path: Path):
    if not path.exists():
        raise UnknownSceneFormatError(f"{path}: no such file or folder")
    for reader in _readers():
        if reader.detect(path):
            return reader
    raise UnknownSceneFormatError(
        f"{path}: not a scene in any supported format ({', '.join(supported_formats())})"
    )


def load_scene(path: str | Path, format: str | None = None, *, downscale: int = 1) -> Scene:
    """Read the scene at `path` (a folder or file); `format` forces a reader by name.

    `downscale` > 1 gives images shrunk by that integer factor and cameras scaled with them: the
    dataset's own `images_{factor}` copy where the format has one, else the originals resized as
    they load (box filter, sizes rounded to the nearest pixel).
    """
    path = Path(path)
    if isinstance(downscale, bool) or not isinstance(downscale, int) or downscale < 1:
        raise SceneError(f"downscale: must be a positive integer, got {downscale!r}")
    reader = _reader_for(path) if format is None else _reader_named(format)
    if downscale == 1:
        return reader.read(path)
    read_downscaled = getattr(reader, "read_downscaled", None)
    scene = read_downscaled(path, downscale) if read_downscaled is not None else None
    return scene if scene is not None else reader.read(path).downscaled(downscale)


def _reader_named(format: str):
    for reader in _readers():
        if reader.FORMAT == format:
            return reader
    raise UnknownSceneFormatError(f"format: unknown format {format!r}, expected one of {supported_formats()}")


__all__ = [
    "SPLITS",
    "Scene",
    "SceneError",
    "SceneFormatError",
    "UnknownSceneFormatError",
    "detect_format",
    "load_scene",
    "supported_formats",
]
