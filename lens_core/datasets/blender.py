"""NeRF-synthetic ("Blender") reader (Mildenhall et al., ECCV 2020: "NeRF").

A scene folder holds `transforms_train.json`, `transforms_val.json` and/or
`transforms_test.json`, each

    {"camera_angle_x": 0.69, "frames": [{"file_path": "./train/r_0", "transform_matrix": [[...] x4]}]}

`file_path` is relative to the folder, usually without extension (".png" is then
appended). `transform_matrix` is camera-to-world in OpenGL camera axes and is converted to
OpenCV axes. Focal = 0.5 W / tan(0.5 camera_angle_x) with W read from the header of the
split's first image; the principal point is the image centre. RGBA images are composited
on white. Scene units are arbitrary (metric_scale None).

Problems in a frame are reported by field (`frames[3].transform_matrix`) and, when the
frame's `file_path` string occurs once in the file, by the line it is on.
"""

from __future__ import annotations

import json
import math
from pathlib import Path, PurePosixPath

import numpy as np

from lens_core.cameras import Intrinsics, opengl_to_opencv
from lens_core.cameras.rotations import is_rotation
from lens_core.datasets.errors import SceneFormatError
from lens_core.datasets.images import ImageFiles
from lens_core.datasets.reading import checked_image_size
from lens_core.datasets.scene import SPLITS, Scene

FORMAT = "blender"

SPLIT_FILES = tuple((split, f"transforms_{split}.json") for split in SPLITS)


def detect(path: Path) -> bool:
    """A folder with a `transforms_{train,val,test}.json`."""
    path = Path(path)
    return path.is_dir() and any((path / name).is_file() for _, name in SPLIT_FILES)


def read(path: Path) -> Scene:
    """Read a NeRF-synthetic scene folder: train, then val, then test frames, in file order."""
    root = Path(path)
    if not root.is_dir():
        raise SceneFormatError(root, "NeRF-synthetic scene folder missing")
    names: list[str] = []
    poses: list[np.ndarray] = []
    intrinsics: list[Intrinsics] = []
    split: list[str] = []
    for split_name, file_name in SPLIT_FILES:
        json_path = root / file_name
        if not json_path.is_file():
            continue
        split_names, split_poses, camera = read_transforms(json_path, root)
        names += split_names
        poses += split_poses
        intrinsics += [camera] * len(split_names)
        split += [split_name] * len(split_names)
    if not names:
        raise SceneFormatError(root, "no frames in transforms_{train,val,test}.json")
    return Scene(
        name=root.name,
        poses=np.stack(poses),  # (N, 4, 4)
        intrinsics=intrinsics,
        split=split,
        images=ImageFiles([root / name for name in names], background=1.0),
        image_names=names,
        source_format=FORMAT,
        metric_scale=None,
        root=root,
    )


def read_transforms(json_path: Path, root: Path) -> tuple[list[str], list[np.ndarray], Intrinsics]:
    """One split file: image names, OpenCV camera-to-world poses and the split's camera."""
    text = _read_text(json_path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SceneFormatError(json_path, f"invalid JSON: {exc.msg}", exc.lineno) from None
    if not isinstance(data, dict):
        raise SceneFormatError(json_path, f"expected a JSON object, got {type(data).__name__}")
    angle = data.get("camera_angle_x")
    if angle is None:
        raise SceneFormatError(json_path, "missing 'camera_angle_x'")
    if isinstance(angle, bool) or not isinstance(angle, int | float) or not 0 < angle < math.pi:
        raise SceneFormatError(json_path, f"camera_angle_x: expected radians in (0, pi), got {angle!r}")
    frames = data.get("frames")
    if not isinstance(frames, list) or not frames:
        raise SceneFormatError(json_path, "'frames': expected a non-empty list")
    names, poses = [], []
    for index, frame in enumerate(frames):
        name, pose = _read_frame(json_path, text, root, index, frame)
        names.append(name)
        poses.append(pose)
    width, height = checked_image_size(root / names[0])
    focal = 0.5 * width / math.tan(0.5 * angle)
    return names, poses, Intrinsics(width, height, fx=focal, fy=focal, cx=width / 2, cy=height / 2)


def _read_frame(json_path: Path, text: str, root: Path, index: int, frame: object) -> tuple[str, np.ndarray]:
    """(image name relative to root, OpenCV camera-to-world) of `frames[index]`."""
    field = f"frames[{index}]"
    if not isinstance(frame, dict):
        raise SceneFormatError(json_path, f"{field}: expected an object, got {type(frame).__name__}")
    file_path = frame.get("file_path")
    if not isinstance(file_path, str) or not file_path:
        raise SceneFormatError(json_path, f"{field}.file_path: expected a non-empty string, got {file_path!r}")
    line = _line_of(text, file_path)

    def fail(problem: str) -> SceneFormatError:
        return SceneFormatError(json_path, f"{field}.{problem}", line)

    name = _image_name(root, file_path)
    if name is None:
        raise fail(f"file_path: image file missing: {root / file_path} (also tried .png)")
    matrix = frame.get("transform_matrix")
    try:
        c2w_gl = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        raise fail("transform_matrix: expected a 4x4 matrix of numbers") from None
    if c2w_gl.shape != (4, 4):
        raise fail(f"transform_matrix: expected 4x4 matrix, got shape {c2w_gl.shape}")
    if not np.all(np.isfinite(c2w_gl)):
        raise fail("transform_matrix: NaN or infinite value in pose")
    if not np.allclose(c2w_gl[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise fail(f"transform_matrix: last row must be [0, 0, 0, 1], got {c2w_gl[3].tolist()}")
    if not is_rotation(c2w_gl[:3, :3], atol=1e-3):
        raise fail("transform_matrix: rotation part is not orthonormal with det +1")
    return name, opengl_to_opencv(c2w_gl)


def _image_name(root: Path, file_path: str) -> str | None:
    """`file_path` (or `file_path`.png) relative to root, normalised ("./train/r_0" -> "train/r_0.png")."""
    relative = PurePosixPath(file_path)
    for candidate in (relative, relative.with_name(relative.name + ".png")):
        if (root / candidate).is_file():
            return str(PurePosixPath(*[part for part in candidate.parts if part != "."]))
    return None


def _line_of(text: str, value: str) -> int | None:
    """1-based line of the JSON string `value` when it occurs exactly once in `text`."""
    needle = json.dumps(value)
    position = text.find(needle)
    if position < 0 or text.find(needle, position + 1) >= 0:
        return None
    return text.count("\n", 0, position) + 1


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneFormatError(path, f"cannot read text file: {exc}") from None
