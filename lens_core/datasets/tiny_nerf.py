"""tiny-NeRF `.npz` reader (the `tiny_nerf_data.npz` of the NeRF authors' tiny_nerf notebook).

Keys: `images` (N, H, W, 3) float in [0, 1] (or uint8), `poses` (N, 4, 4) camera-to-world
in OpenGL camera axes (converted to OpenCV), `focal` a scalar in pixels. The principal
point is the image centre. Loaded with allow_pickle=False; the images stay in one array.

Split rule, in order:
1. optional integer keys `i_test` and `i_val` list the test / val frame indices, the rest
   is train;
2. otherwise the last min(6, N // 10) frames are test and the rest train. For the original
   106-frame file this is its convention (100 train, last 6 test); files of fewer than 10
   frames are all train.

Frames are named `frame_00000`, ... (the file has no image names). Scene units are
arbitrary (metric_scale None).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from lens_core.cameras import Intrinsics, opengl_to_opencv
from lens_core.cameras.rotations import is_rotation
from lens_core.datasets.errors import SceneFormatError
from lens_core.datasets.images import ImageArray
from lens_core.datasets.scene import Scene

FORMAT = "tiny_nerf"

REQUIRED_KEYS = ("images", "poses", "focal")
MAX_DEFAULT_TEST_FRAMES = 6


def detect(path: Path) -> bool:
    """An `.npz` whose archive lists images, poses and focal (reads the zip directory only)."""
    path = Path(path)
    if not (path.is_file() and path.suffix == ".npz"):
        return False
    try:
        with zipfile.ZipFile(path) as archive:
            members = set(archive.namelist())
    except (OSError, zipfile.BadZipFile):
        return False
    return all(f"{key}.npy" in members for key in REQUIRED_KEYS)


def read(path: Path) -> Scene:
    """Read a tiny-NeRF `.npz` (see the module docstring for keys and the split rule)."""
    path = Path(path)
    arrays = _load_arrays(path)
    images, poses_gl, focal = arrays["images"], arrays["poses"], arrays["focal"]
    if images.ndim != 4 or images.shape[-1] != 3 or images.shape[0] == 0:
        raise SceneFormatError(path, f"images: expected shape (N, H, W, 3) with N > 0, got {images.shape}")
    if not (np.issubdtype(images.dtype, np.floating) or images.dtype == np.uint8):
        raise SceneFormatError(path, f"images: expected float or uint8 values, got dtype {images.dtype}")
    n, height, width = images.shape[:3]
    if poses_gl.shape != (n, 4, 4):
        raise SceneFormatError(path, f"poses: expected shape ({n}, 4, 4) for {n} images, got {poses_gl.shape}")
    poses_gl = _check_poses(path, poses_gl.astype(np.float64))
    if focal.size != 1 or not np.issubdtype(focal.dtype, np.number):
        raise SceneFormatError(path, f"focal: expected one number, got shape {focal.shape} dtype {focal.dtype}")
    focal_px = float(focal.reshape(()))
    if not (np.isfinite(focal_px) and focal_px > 0):
        raise SceneFormatError(path, f"focal: expected a positive number, got {focal_px}")
    camera = Intrinsics(width, height, fx=focal_px, fy=focal_px, cx=width / 2, cy=height / 2)
    return Scene(
        name=path.stem,
        poses=opengl_to_opencv(poses_gl),  # (N, 4, 4)
        intrinsics=(camera,) * n,
        split=split_frames(path, n, arrays.get("i_val"), arrays.get("i_test")),
        images=ImageArray(images),
        image_names=[f"frame_{i:05d}" for i in range(n)],
        source_format=FORMAT,
        metric_scale=None,
        root=path,
    )


def split_frames(path: Path, n: int, i_val: np.ndarray | None, i_test: np.ndarray | None) -> list[str]:
    """Per-frame split of n frames by the rule in the module docstring."""
    if i_val is None and i_test is None:
        n_test = min(MAX_DEFAULT_TEST_FRAMES, n // 10)
        return ["train"] * (n - n_test) + ["test"] * n_test
    split = ["train"] * n
    for key, indices, name in (("i_val", i_val, "val"), ("i_test", i_test, "test")):
        if indices is None:
            continue
        if not np.issubdtype(indices.dtype, np.integer) or indices.ndim > 1:
            problem = f"{key}: expected a 1-D integer array, got shape {indices.shape} dtype {indices.dtype}"
            raise SceneFormatError(path, problem)
        for index in indices.reshape(-1).tolist():
            if not 0 <= index < n:
                raise SceneFormatError(path, f"{key}: frame index {index} out of range for {n} frames")
            if split[index] != "train":
                raise SceneFormatError(path, f"{key}: frame {index} is already in split {split[index]!r}")
            split[index] = name
    return split


def _load_arrays(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise SceneFormatError(path, "file missing")
    if not zipfile.is_zipfile(path):
        raise SceneFormatError(path, "not an .npz archive (not a zip file)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except ValueError as exc:  # among others, object arrays: allow_pickle=False refuses to unpickle
        raise SceneFormatError(path, f"cannot load arrays: {exc}") from None
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise SceneFormatError(path, f"not a readable .npz archive: {exc}") from None
    missing = [key for key in REQUIRED_KEYS if key not in arrays]
    if missing:
        raise SceneFormatError(path, f"missing key(s) {missing} (has {sorted(arrays)})")
    return arrays


def _check_poses(path: Path, poses_gl: np.ndarray) -> np.ndarray:
    finite = np.all(np.isfinite(poses_gl), axis=(1, 2))
    if not finite.all():
        raise SceneFormatError(path, f"poses[{int(np.argmin(finite))}]: NaN or infinite value in pose")
    bottom = np.all(np.abs(poses_gl[:, 3] - [0.0, 0.0, 0.0, 1.0]) < 1e-6, axis=1)
    if not bottom.all():
        raise SceneFormatError(path, f"poses[{int(np.argmin(bottom))}]: last row must be [0, 0, 0, 1]")
    rigid = is_rotation(poses_gl[:, :3, :3], atol=1e-3)
    if not rigid.all():
        raise SceneFormatError(path, f"poses[{int(np.argmin(rigid))}]: rotation part is not orthonormal with det +1")
    return poses_gl
