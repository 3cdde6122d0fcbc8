"""The one scene type every reader returns."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lens_core.cameras import Intrinsics, camera_centres, check_poses
from lens_core.datasets.depth import DepthFiles
from lens_core.datasets.errors import SceneError
from lens_core.datasets.images import (
    ImageFiles,
    ImageSource,
    SceneImageError,
    check_image_file,
    downscale_images,
    downscaled_size,
)

SPLITS = ("train", "val", "test")


@dataclass(frozen=True, eq=False)
class Scene:
    """Posed images of one scene: poses are (N, 4, 4) camera-to-world in OpenCV axes."""

    name: str
    """Human-readable scene name (usually the folder name)."""
    poses: np.ndarray
    """(N, 4, 4) float64 camera-to-world poses, OpenCV camera axes."""
    intrinsics: tuple[Intrinsics, ...]
    """One pinhole camera per frame."""
    split: tuple[str, ...]
    """Per-frame split: "train", "val" or "test"."""
    images: ImageSource
    """Lazily loaded images, float32 (H, W, 3) in [0, 1]."""
    image_names: tuple[str, ...]
    """Per-frame image name, relative to the scene root (stable across readers and writers)."""
    appearance_ids: np.ndarray = field(default=None)  # type: ignore[assignment]
    """(N,) int64 appearance index per frame (NeRF-W embedding row); defaults to 0..N-1."""
    source_format: str = "unknown"
    """Which reader produced the scene (e.g. "7scenes", "colmap")."""
    metric_scale: float | None = None
    """Metres per scene unit when known (1.0 for metric data), else None."""
    root: Path | None = None
    """Folder or file the scene was read from."""
    depths: DepthFiles | None = None
    """Per-frame depth maps (z in scene units, NaN where invalid) when the data has them, else None."""

    def __post_init__(self) -> None:
        try:
            poses = check_poses(self.poses, "poses")
        except ValueError as exc:
            raise SceneError(f"scene {self.name!r}: {exc}") from None
        object.__setattr__(self, "poses", poses)
        n = poses.shape[0]
        if n == 0:
            raise SceneError(f"scene {self.name!r}: no frames")
        ids = np.arange(n) if self.appearance_ids is None else np.asarray(self.appearance_ids)
        object.__setattr__(self, "appearance_ids", ids.astype(np.int64))
        object.__setattr__(self, "intrinsics", tuple(self.intrinsics))
        object.__setattr__(self, "split", tuple(self.split))
        object.__setattr__(self, "image_names", tuple(self.image_names))
        for name in ("intrinsics", "split", "image_names", "appearance_ids"):
            if len(getattr(self, name)) != n:
                raise SceneError(f"scene {self.name!r}: {name} has {len(getattr(self, name))} entries for {n} frames")
        if self.depths is not None and len(self.depths) != n:
            raise SceneError(f"scene {self.name!r}: depths has {len(self.depths)} entries for {n} frames")
        if len(self.images) != n:
            raise SceneError(f"scene {self.name!r}: images has {len(self.images)} entries for {n} frames")
        bad = sorted(set(self.split) - set(SPLITS))
        if bad:
            raise SceneError(f"scene {self.name!r}: split: unknown value(s) {bad}, expected one of {SPLITS}")
        if self.metric_scale is not None and not (np.isfinite(self.metric_scale) and self.metric_scale > 0):
            raise SceneError(f"scene {self.name!r}: metric_scale must be positive, got {self.metric_scale}")

    def __len__(self) -> int:
        return self.poses.shape[0]

    def image(self, index: int) -> np.ndarray:
        """Frame `index` as float32 (H, W, 3) in [0, 1]."""
        return self.images.load(index)

    def depth(self, index: int) -> np.ndarray | None:
        """Frame `index`'s (H, W) depth map in scene units (NaN where invalid), or None when the scene has none."""
        return None if self.depths is None else self.depths.load(index)

    def indices(self, split: str) -> np.ndarray:
        """Frame indices of one split."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        return np.array([i for i, s in enumerate(self.split) if s == split], dtype=np.int64)

    def select(self, indices: Sequence[int]) -> Scene:
        """A scene holding only the given frames, in that order."""
        idx = [int(i) for i in indices]
        return Scene(
            name=self.name,
            poses=self.poses[idx],
            intrinsics=tuple(self.intrinsics[i] for i in idx),
            split=tuple(self.split[i] for i in idx),
            images=self.images.select(idx),
            image_names=tuple(self.image_names[i] for i in idx),
            appearance_ids=self.appearance_ids[idx],
            source_format=self.source_format,
            metric_scale=self.metric_scale,
            root=self.root,
            depths=None if self.depths is None else self.depths.select(idx),
        )

    def split_scene(self, split: str) -> Scene:
        """The frames of one split as a scene."""
        return self.select(self.indices(split))

    def downscaled(self, factor: int) -> Scene:
        """The scene with every image shrunk by an integer `factor` as it loads, and its cameras with them."""
        if int(factor) != factor or factor < 1:
            raise SceneError(f"downscale: must be a positive integer, got {factor!r}")
        if factor == 1:
            return self
        intrinsics = tuple(k.resized(*downscaled_size(k.width, k.height, factor)) for k in self.intrinsics)
        depths = None if self.depths is None else self.depths.downscaled(factor)
        return dataclasses.replace(self, intrinsics=intrinsics, images=downscale_images(self.images, factor),
                                   depths=depths)

    def check_images(self, on_image: Callable[[int], None] | None = None) -> list[SceneImageError]:
        """Decode every image (files fully, other sources by loading them) and return the failures, in order.

        `on_image(index)` is called after each image, for progress bars.
        """
        failures = []
        paths = self.images.paths if isinstance(self.images, ImageFiles) else None
        for index in range(len(self)):
            try:
                if paths is not None:
                    check_image_file(paths[index])
                else:
                    self.images.load(index)
            except SceneImageError as exc:
                failures.append(exc)
            if on_image is not None:
                on_image(index)
        return failures

    @property
    def camera_centres(self) -> np.ndarray:
        """(N, 3) camera centres."""
        return camera_centres(self.poses)

    def summary(self) -> dict:
        """Counts, resolution and bounds, for CLIs and the API."""
        centres = self.camera_centres
        sizes = sorted({(k.width, k.height) for k in self.intrinsics})
        return {
            "name": self.name,
            "format": self.source_format,
            "frames": len(self),
            "splits": {s: int(len(self.indices(s))) for s in SPLITS if len(self.indices(s))},
            "resolutions": [list(s) for s in sizes],
            "bounds_min": centres.min(axis=0).tolist(),
            "bounds_max": centres.max(axis=0).tolist(),
            "metric_scale": self.metric_scale,
        }
