"""LLFF scenes: `poses_bounds.npy` plus an `images/` folder (Mildenhall et al. 2019, "Local Light Field Fusion").

`poses_bounds.npy` is an (N, 17) float array. Row i is a 3x5 matrix flattened row-major,
[R | t | hwf], then the near and far depth bounds. R holds the camera axes in world
coordinates as columns in LLFF's [down, right, backwards] order, t is the camera centre
and hwf = (image height, image width, focal length in pixels). Rows follow the image files
sorted by name, as LLFF's `imgs2poses` writes them.

Conversion to OpenCV camera-to-world axes [right, down, forward]:
x_cv = R[:, 1], y_cv = R[:, 0], z_cv = -R[:, 2]. (NeRF's `load_llff_data` turns the same
columns into OpenGL [right, up, back] = [R[:, 1], -R[:, 0], R[:, 2]]; flipping y and z of
that gives ours.)

Images are read from `images/` (or the folder named by `image_folder`, for example
`images_4`, which `read_downscaled` picks for `load_scene(..., downscale=4)`); the focal
length is scaled by the actual image size over the (h, w) in the file, and the principal
point is the image centre. Split: every 8th image, counting from
the first (sorted by name), is "test", the rest "train" (NeRF's `llffhold=8`). The near/far
bounds are checked but not kept: `Scene` has no field for them. `metric_scale` is None
(COLMAP scale).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lens_core.cameras import Intrinsics, make_pose
from lens_core.cameras.rotations import is_rotation
from lens_core.datasets.errors import SceneFormatError
from lens_core.datasets.images import ImageFiles, image_size
from lens_core.datasets.scene import Scene

FORMAT = "llff"
POSES_FILE = "poses_bounds.npy"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
LLFF_HOLD = 8
"""Every LLFF_HOLD-th frame (sorted by name, starting with the first) is a test frame."""


def holdout_split(count: int, every: int = LLFF_HOLD) -> tuple[str, ...]:
    """NeRF's `llffhold` split: frames 0, every, 2 * every, ... are "test", the rest "train"."""
    return tuple("test" if i % every == 0 else "train" for i in range(count))


def detect(path: Path) -> bool:
    """A `poses_bounds.npy` file, or a folder holding one."""
    path = Path(path)
    if path.is_file():
        return path.name == POSES_FILE
    return (path / POSES_FILE).is_file()


def llff_to_opencv(rotation_drb: np.ndarray) -> np.ndarray:
    """(..., 3, 3) LLFF [down, right, backwards] axis columns -> OpenCV [right, down, forward]."""
    rotation_drb = np.asarray(rotation_drb, dtype=np.float64)
    down, right, back = rotation_drb[..., :, 0], rotation_drb[..., :, 1], rotation_drb[..., :, 2]
    return np.stack([right, down, -back], axis=-1)


def opencv_to_llff(rotation_cv: np.ndarray) -> np.ndarray:
    """(..., 3, 3) OpenCV [right, down, forward] axis columns -> LLFF [down, right, backwards]."""
    rotation_cv = np.asarray(rotation_cv, dtype=np.float64)
    right, down, forward = rotation_cv[..., :, 0], rotation_cv[..., :, 1], rotation_cv[..., :, 2]
    return np.stack([down, right, -forward], axis=-1)


def _load_poses_bounds(path: Path) -> np.ndarray:
    try:
        array = np.load(path, allow_pickle=False)
    except ValueError as exc:  # pickled object arrays and files that are not .npy
        raise SceneFormatError(path, f"not a plain numeric .npy array: {exc}") from None
    except OSError as exc:
        raise SceneFormatError(path, f"cannot read: {exc}") from None
    if not isinstance(array, np.ndarray) or not np.issubdtype(array.dtype, np.number):
        raise SceneFormatError(path, f"expected a numeric array, got dtype {getattr(array, 'dtype', type(array))}")
    if array.ndim != 2 or array.shape[1] != 17 or array.shape[0] == 0:
        raise SceneFormatError(path, f"expected shape (N, 17) with N >= 1, got {array.shape}")
    array = array.astype(np.float64)
    bad_rows = np.flatnonzero(~np.all(np.isfinite(array), axis=1))
    if bad_rows.size:
        raise SceneFormatError(path, f"row {bad_rows[0] + 1}: NaN or infinite value")
    return array


def _image_files(folder: Path, count: int, poses_path: Path) -> list[Path]:
    if not folder.is_dir():
        raise SceneFormatError(folder, f"image folder does not exist (needed for the {count} poses in {poses_path})")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if len(files) != count:
        raise SceneFormatError(
            folder, f"has {len(files)} image files ({'/'.join(IMAGE_SUFFIXES)}) for {count} rows in {poses_path}"
        )
    return files


def read(path: Path, *, image_folder: str = "images") -> Scene:
    """Read an LLFF scene folder (or its `poses_bounds.npy`); `image_folder` is relative to the scene folder."""
    path = Path(path)
    poses_path = path if path.is_file() else path / POSES_FILE
    root = poses_path.parent
    if not poses_path.is_file():
        raise SceneFormatError(poses_path, "file does not exist")
    array = _load_poses_bounds(poses_path)
    n = array.shape[0]
    files = _image_files(root / image_folder, n, poses_path)

    matrices = array[:, :15].reshape(n, 3, 5)  # (N, 3, 5) = [R | t | hwf]
    rotations = llff_to_opencv(matrices[:, :, :3])  # (N, 3, 3)
    centres = matrices[:, :, 3]  # (N, 3)
    hwf = matrices[:, :, 4]  # (N, 3)
    near, far = array[:, 15], array[:, 16]

    intrinsics = []
    for i, file in enumerate(files):
        row = f"row {i + 1} ({file.name})"
        if not is_rotation(rotations[i], atol=1e-3):
            raise SceneFormatError(poses_path, f"{row}: rotation columns are not orthonormal with det +1")
        height, width, focal = hwf[i]
        if height <= 0 or width <= 0 or focal <= 0:
            raise SceneFormatError(poses_path, f"{row}: h, w and focal must be positive, got {hwf[i].tolist()}")
        if not 0 <= near[i] < far[i]:
            raise SceneFormatError(poses_path, f"{row}: bounds must satisfy 0 <= near < far, got {near[i]}, {far[i]}")
        try:
            actual_w, actual_h = image_size(file)
        except OSError as exc:
            raise SceneFormatError(file, f"cannot read image: {exc}") from None
        # hwf describes the images COLMAP saw; a downscaled copy scales the focal with it.
        fx, fy = focal * actual_w / width, focal * actual_h / height
        intrinsics.append(Intrinsics(actual_w, actual_h, fx, fy, actual_w / 2, actual_h / 2))

    return Scene(
        name=root.resolve().name,
        poses=make_pose(rotations, centres),
        intrinsics=tuple(intrinsics),
        split=holdout_split(n),
        images=ImageFiles(files),
        image_names=tuple(file.relative_to(root).as_posix() for file in files),
        source_format=FORMAT,
        metric_scale=None,
        root=root,
    )


def read_downscaled(path: Path, factor: int) -> Scene | None:
    """The scene read from its `images_{factor}` folder (LLFF's pre-shrunk copies), or None without one."""
    path = Path(path)
    root = path.parent if path.is_file() else path
    folder = f"images_{factor}"
    return read(path, image_folder=folder) if (root / folder).is_dir() else None
