"""nerfstudio / instant-ngp `transforms.json` scenes: reader and writers.

Reading. `read(path)` takes a folder holding `transforms.json` or any `.json` file in that
layout. Frames keep the file's order; `file_path` is relative to the JSON's folder (a path
without a suffix also matches `.png`/`.jpg`/`.jpeg`, as in NeRF-synthetic files).
`transform_matrix` is camera-to-world in OpenGL camera axes (x right, y up, looking down
-z) and is converted to OpenCV axes. Intrinsics come from the frame, else the top level:
`w`, `h` (else the image file's size), `fl_x`, `fl_y` (else instant-ngp's `camera_angle_x`
/ `camera_angle_y`: f = w / (2 tan(angle / 2)); a missing one copies the other), `cx`, `cy`
(else the image centre), and OpenCV distortion `k1`, `k2`, `k3`, `p1`, `p2`. nerfstudio's
`k4` (a fourth radial term) must be zero. `camera_model` OPENCV (the default), PINHOLE,
SIMPLE_PINHOLE, SIMPLE_RADIAL or RADIAL; fisheye and equirectangular cameras raise
SceneFormatError. nerfstudio's `applied_transform` (the transform it already applied to its
COLMAP world) is ignored: the frames' poses are taken as they are.

Downscaled copies: `read_downscaled(path, factor)` reads nerfstudio's `images_{factor}/`
folders (its `downscale_factor`: every `file_path` under `images/` has a shrunk copy of the
same name under `images_{factor}/`), keeps the original names (the split lists use them) and
scales each camera to its copy's size; without a complete copy it answers None.

Splits: nerfstudio's top-level `train_filenames` / `val_filenames` / `test_filenames`; when
any is present every frame must be in exactly one. Without them, every frame is "train".

LENS extensions (ignored by nerfstudio): a top-level `metric_scale` (metres per scene
unit) and a per-frame integer `appearance_id` (the NeRF-W embedding row; all frames or
none, else 0..N-1), so that scenes written here keep their scale and appearance ids.

Writing. `write_transforms_json` writes the file from names, OpenCV poses and intrinsics
alone (for synthetic views that have no images yet); `write_nerfstudio` writes a Scene,
referencing its image files or saving its images as PNGs. Intrinsics go at the top level
when all frames share them, else into every frame. JSON line numbers are given only for
syntax errors; other errors name the field, e.g. `frames[3].transform_matrix`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import posixpath
import shutil
from collections.abc import Sequence
from pathlib import Path, PurePosixPath

import numpy as np
from tqdm import tqdm

from lens_core.cameras import Distortion, Intrinsics, check_poses, opencv_to_opengl, opengl_to_opencv
from lens_core.cameras.rotations import is_rotation
from lens_core.datasets.errors import SceneFormatError
from lens_core.datasets.images import ImageFiles, image_size
from lens_core.datasets.scene import SPLITS, Scene
from lens_pictures.png import save_png

FORMAT = "nerfstudio"
TRANSFORMS_FILE = "transforms.json"
PERSPECTIVE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
SPLIT_KEYS = {split: f"{split}_filenames" for split in SPLITS}
IMPLIED_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


def detect(path: Path) -> bool:
    """A `.json` file, or a folder holding `transforms.json`."""
    path = Path(path)
    if path.is_file():
        return path.suffix.lower() == ".json"
    return (path / TRANSFORMS_FILE).is_file()


# ------------------------------------------------------------------- reading


class _Fields:
    """Typed look-ups in one frame with the top level as fallback, raising SceneFormatError naming the field."""

    def __init__(self, path: Path, meta: dict, frame: dict, index: int) -> None:
        self.path, self.meta, self.frame, self.index = path, meta, frame, index

    def name(self, key: str) -> str:
        return f"frames[{self.index}].{key}" if key in self.frame else key

    def has(self, key: str) -> bool:
        return key in self.frame or key in self.meta

    def raw(self, key: str, default: object = None) -> object:
        return self.frame.get(key, self.meta.get(key, default))

    def number(self, key: str, default: float | None = None) -> float | None:
        value = self.raw(key)
        if value is None:
            return default
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise SceneFormatError(self.path, f"{self.name(key)}: expected a finite number, got {value!r}")
        return float(value)

    def size(self, key: str) -> int:
        value = self.number(key)
        if value is None or value != int(value) or value <= 0:
            raise SceneFormatError(self.path, f"{self.name(key)}: expected a positive integer, got {self.raw(key)!r}")
        return int(value)

    def error(self, problem: str) -> SceneFormatError:
        return SceneFormatError(self.path, f"frames[{self.index}]: {problem}")


def _load_json(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneFormatError(path, f"cannot read: {exc}") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SceneFormatError(path, f"not valid JSON: {exc.msg} (column {exc.colno})", line=exc.lineno) from None
    if not isinstance(meta, dict):
        raise SceneFormatError(path, f"expected a JSON object at the top level, got {type(meta).__name__}")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise SceneFormatError(path, "frames: expected a non-empty list of frames")
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict):
            raise SceneFormatError(path, f"frames[{i}]: expected an object, got {type(frame).__name__}")
    return meta


def _normalise_name(name: str) -> str:
    return posixpath.normpath(name)


def _image_file(fields: _Fields, root: Path) -> tuple[Path, str, str]:
    """(image file, name relative to the JSON folder, file_path as written and normalised)."""
    file_path = fields.frame.get("file_path")
    if not isinstance(file_path, str) or not file_path:
        raise SceneFormatError(fields.path, f"frames[{fields.index}].file_path: expected a path, got {file_path!r}")
    name = _normalise_name(file_path)
    candidates = [name]
    if not PurePosixPath(name).suffix:
        candidates += [name + suffix for suffix in IMPLIED_SUFFIXES]
    for candidate in candidates:
        if (root / candidate).is_file():
            return root / candidate, candidate, name
    raise SceneFormatError(fields.path, f"frames[{fields.index}].file_path: image file {root / name} does not exist")


def _pose(fields: _Fields) -> np.ndarray:
    key = f"frames[{fields.index}].transform_matrix"
    value = fields.frame.get("transform_matrix")
    try:
        matrix = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        matrix = None
    if matrix is None or matrix.shape != (4, 4):
        shape = None if matrix is None else matrix.shape
        raise SceneFormatError(fields.path, f"{key}: expected a 4x4 matrix of numbers, got shape {shape}")
    if not np.all(np.isfinite(matrix)):
        raise SceneFormatError(fields.path, f"{key}: NaN or infinite entries")
    if not np.allclose(matrix[3], [0, 0, 0, 1], atol=1e-6):
        raise SceneFormatError(fields.path, f"{key}: last row must be [0, 0, 0, 1], got {matrix[3].tolist()}")
    if not is_rotation(matrix[:3, :3], atol=1e-3):
        raise SceneFormatError(fields.path, f"{key}: rotation part is not orthonormal with det +1")
    return opengl_to_opencv(matrix)


def _intrinsics(fields: _Fields, file: Path) -> Intrinsics:
    model = fields.raw("camera_model", "OPENCV")
    if model not in PERSPECTIVE_MODELS:
        raise SceneFormatError(
            fields.path,
            f"{fields.name('camera_model')}: camera model {model!r} is not supported "
            f"(supported: {', '.join(PERSPECTIVE_MODELS)})",
        )
    if fields.has("w") and fields.has("h"):
        width, height = fields.size("w"), fields.size("h")
    else:
        try:
            width, height = image_size(file)
        except OSError as exc:
            raise SceneFormatError(file, f"cannot read image: {exc}") from None
    fx, fy = fields.number("fl_x"), fields.number("fl_y")
    # instant-ngp: camera_angle_x is the horizontal field of view, f = 0.5 w / tan(0.5 angle).
    angle_x, angle_y = fields.number("camera_angle_x"), fields.number("camera_angle_y")
    fx = fx if fx is not None or angle_x is None else 0.5 * width / math.tan(0.5 * angle_x)
    fy = fy if fy is not None or angle_y is None else 0.5 * height / math.tan(0.5 * angle_y)
    if fx is None and fy is None:
        raise fields.error("no focal length: expected fl_x / fl_y or camera_angle_x, per frame or at the top level")
    fx, fy = (fy if fx is None else fx), (fx if fy is None else fy)
    if fields.number("k4", 0.0) != 0.0:
        raise SceneFormatError(fields.path, f"{fields.name('k4')}: a fourth radial coefficient is not supported")
    distortion = Distortion(*(fields.number(key, 0.0) for key in ("k1", "k2", "p1", "p2", "k3")))
    try:
        return Intrinsics(
            width, height, fx, fy, fields.number("cx", width / 2), fields.number("cy", height / 2), distortion
        )
    except ValueError as exc:
        raise fields.error(str(exc)) from None


def _split(path: Path, meta: dict, frame_names: list[tuple[str, str]]) -> tuple[str, ...]:
    """Per-frame split from the `*_filenames` lists; frame_names holds (resolved name, file_path) pairs."""
    if not any(key in meta for key in SPLIT_KEYS.values()):
        return ("train",) * len(frame_names)
    split_of: dict[str, str] = {}
    for split, key in SPLIT_KEYS.items():
        names = meta.get(key, [])
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise SceneFormatError(path, f"{key}: expected a list of file names")
        for name in map(_normalise_name, names):
            if name in split_of:
                raise SceneFormatError(path, f"{key}: {name!r} is also in {SPLIT_KEYS[split_of[name]]}")
            split_of[name] = split
    known = {name for pair in frame_names for name in pair}
    for name in split_of:
        if name not in known:
            raise SceneFormatError(path, f"{SPLIT_KEYS[split_of[name]]}: {name!r} is not the file of any frame")
    splits = []
    for i, (resolved, written) in enumerate(frame_names):
        split = split_of.get(resolved, split_of.get(written))
        if split is None:
            raise SceneFormatError(path, f"frames[{i}] ({written!r}) is in none of {', '.join(SPLIT_KEYS.values())}")
        splits.append(split)
    return tuple(splits)


def _appearance_ids(path: Path, frames: list[dict]) -> np.ndarray | None:
    present = ["appearance_id" in frame for frame in frames]
    if not any(present):
        return None
    if not all(present):
        missing = present.index(False)
        raise SceneFormatError(path, f"frames[{missing}].appearance_id: missing while other frames have one")
    for i, frame in enumerate(frames):
        value = frame["appearance_id"]
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise SceneFormatError(path, f"frames[{i}].appearance_id: expected a non-negative integer, got {value!r}")
    return np.array([frame["appearance_id"] for frame in frames], dtype=np.int64)


def _metric_scale(path: Path, meta: dict) -> float | None:
    value = meta.get("metric_scale")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not (math.isfinite(value) and value > 0):
        raise SceneFormatError(path, f"metric_scale: expected a positive number (metres per scene unit), got {value!r}")
    return float(value)


def read(path: Path) -> Scene:
    """Read a `transforms.json` (or the folder holding one)."""
    path = Path(path)
    json_path = path / TRANSFORMS_FILE if path.is_dir() else path
    root = json_path.parent
    meta = _load_json(json_path)
    frames = meta["frames"]
    files, names, written, poses, intrinsics = [], [], [], [], []
    for i, frame in enumerate(frames):
        fields = _Fields(json_path, meta, frame, i)
        file, name, file_path = _image_file(fields, root)
        files.append(file)
        names.append(name)
        written.append(file_path)
        poses.append(_pose(fields))
        intrinsics.append(_intrinsics(fields, file))
    return Scene(
        name=root.resolve().name,
        poses=np.stack(poses),
        intrinsics=tuple(intrinsics),
        split=_split(json_path, meta, list(zip(names, written, strict=True))),
        images=ImageFiles(files),
        image_names=tuple(names),
        appearance_ids=_appearance_ids(json_path, frames),
        source_format=FORMAT,
        metric_scale=_metric_scale(json_path, meta),
        root=root,
    )


def read_downscaled(path: Path, factor: int) -> Scene | None:
    """The scene with its images from `images_{factor}/` (see the module docstring), or None without them."""
    scene = read(path)
    root = scene.root
    shrunk = []
    for name in scene.image_names:
        parts = PurePosixPath(name).parts
        if len(parts) < 2 or parts[0] != "images" or not (root / f"images_{factor}" / Path(*parts[1:])).is_file():
            return None
        shrunk.append(root / f"images_{factor}" / Path(*parts[1:]))
    try:
        sizes = [image_size(file) for file in shrunk]
    except OSError as exc:
        raise SceneFormatError(root / f"images_{factor}", f"cannot read image header: {exc}") from None
    intrinsics = tuple(camera.resized(*size) for camera, size in zip(scene.intrinsics, sizes, strict=True))
    return dataclasses.replace(scene, intrinsics=intrinsics, images=ImageFiles(shrunk))


# ------------------------------------------------------------------- writing


def _intrinsics_fields(camera: Intrinsics, with_distortion: bool) -> dict:
    out = {"w": camera.width, "h": camera.height}
    out.update({"fl_x": camera.fx, "fl_y": camera.fy, "cx": camera.cx, "cy": camera.cy})
    if with_distortion:
        d = camera.distortion or Distortion()
        out.update({"k1": d.k1, "k2": d.k2, "k3": d.k3, "k4": 0.0, "p1": d.p1, "p2": d.p2})
    return out


def write_transforms_json(
    path: str | Path,
    image_names: Sequence[str],
    poses: np.ndarray,
    intrinsics: Intrinsics | Sequence[Intrinsics],
    *,
    split: Sequence[str] | None = None,
    appearance_ids: Sequence[int] | np.ndarray | None = None,
    metric_scale: float | None = None,
) -> Path:
    """Write a nerfstudio `transforms.json` at `path` from OpenCV camera-to-world `poses` (N, 4, 4).

    `image_names` become the frames' `file_path` (relative to the JSON's folder); the images
    need not exist. `split` defaults to all "train"; the three `*_filenames` lists are always
    written. Returns the path written.
    """
    path = Path(path)
    poses = check_poses(poses, "poses")  # (N, 4, 4)
    n = poses.shape[0]
    names = [str(name) for name in image_names]
    cameras = [intrinsics] * n if isinstance(intrinsics, Intrinsics) else list(intrinsics)
    split = ["train"] * n if split is None else list(split)
    ids = None if appearance_ids is None else [int(i) for i in appearance_ids]
    for what, values in (("image_names", names), ("intrinsics", cameras), ("split", split), ("appearance_ids", ids)):
        if values is not None and len(values) != n:
            raise ValueError(f"{what}: {len(values)} entries for {n} poses")
    bad = sorted(set(split) - set(SPLITS))
    if bad:
        raise ValueError(f"split: unknown value(s) {bad}, expected one of {SPLITS}")
    if len(set(names)) != n:
        raise ValueError("image_names: names must be unique (the split lists refer to frames by name)")
    if metric_scale is not None and not (math.isfinite(metric_scale) and metric_scale > 0):
        raise ValueError(f"metric_scale: must be positive, got {metric_scale}")

    shared = all(camera == cameras[0] for camera in cameras)
    with_distortion = any(camera.distortion is not None for camera in cameras)
    meta: dict = {"camera_model": "OPENCV"}
    if shared:
        meta.update(_intrinsics_fields(cameras[0], with_distortion))
    if metric_scale is not None:
        meta["metric_scale"] = float(metric_scale)
    frames = []
    for i in range(n):
        frame: dict = {"file_path": names[i], "transform_matrix": opencv_to_opengl(poses[i]).tolist()}
        if not shared:
            frame.update(_intrinsics_fields(cameras[i], with_distortion))
        if ids is not None:
            frame["appearance_id"] = ids[i]
        frames.append(frame)
    meta["frames"] = frames
    for name_split, key in SPLIT_KEYS.items():
        meta[key] = [name for name, s in zip(names, split, strict=True) if s == name_split]

    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    os.replace(partial, path)
    return path


def _output_name(name: str, suffix: str) -> PurePosixPath:
    """A safe relative output path for an image: the scene's name, kept inside the output folder."""
    relative = PurePosixPath(name)
    if relative.is_absolute() or ".." in relative.parts:
        relative = PurePosixPath(relative.name)
    if len(relative.parts) == 1:
        relative = PurePosixPath("images") / relative
    return relative.with_suffix(suffix)


def write_nerfstudio(
    scene: Scene, destination: str | Path, *, copy_images: bool = False, show_progress: bool = True
) -> Path:
    """Write `scene` as nerfstudio data at `destination` (a `.json` path, or a folder for `transforms.json`).

    Image files (an `ImageFiles` source) are referenced where they are, by a path relative to
    the JSON's folder, unless `copy_images`, which copies them beside it under their scene
    names. Other sources (arrays, renderers) are saved as PNGs there. Returns the JSON path.
    """
    destination = Path(destination)
    json_path = destination if destination.suffix.lower() == ".json" else destination / TRANSFORMS_FILE
    folder = json_path.parent
    folder.mkdir(parents=True, exist_ok=True)
    files = scene.images.paths if isinstance(scene.images, ImageFiles) else None

    if files is not None and not copy_images:
        names = [Path(os.path.relpath(file, folder)).as_posix() for file in files]
    else:
        suffixes = [file.suffix for file in files] if files is not None else [".png"] * len(scene)
        outputs = [_output_name(name, suffix) for name, suffix in zip(scene.image_names, suffixes, strict=True)]
        if len(set(outputs)) != len(outputs):
            raise ValueError("write_nerfstudio: image names collide once made relative; rename the frames first")
        disable = None if show_progress else True
        for i in tqdm(range(len(scene)), desc="writing images", unit="image", disable=disable):
            target = folder / outputs[i]
            target.parent.mkdir(parents=True, exist_ok=True)
            if files is None:
                save_png(scene.image(i), target)
            elif not (target.exists() and os.path.samefile(files[i], target)):
                shutil.copy2(files[i], target)
        names = [output.as_posix() for output in outputs]

    return write_transforms_json(
        json_path,
        names,
        scene.poses,
        scene.intrinsics,
        split=scene.split,
        appearance_ids=scene.appearance_ids,
        metric_scale=scene.metric_scale,
    )
