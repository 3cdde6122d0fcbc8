"""COLMAP sparse models (text or binary) as a Scene.

Layout. `read(path)` accepts a scene folder holding `sparse/0/` or `sparse/`, or the model
folder itself. A model is `cameras.bin` + `images.bin` or `cameras.txt` + `images.txt`
(binary first when both are there, as COLMAP's own `read_model`); `points3D.*` is not
needed. The scene root is the folder above `sparse/`, or the model folder itself when it is
not inside one; images are `<root>/images/<NAME>` unless `image_folder` names another
folder. When a camera's images have another size than the camera (a downscaled copy such
as `images_4`), its intrinsics are scaled to the image size.

Cameras. SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, and FULL_OPENCV whose
rational coefficients k4..k6 are zero; radial and tangential coefficients map to OpenCV's
k1, k2, p1, p2, k3, which COLMAP's models share. Other models raise SceneFormatError.
COLMAP puts the centre of the top-left pixel at (0.5, 0.5), as `Intrinsics` does.

Poses. An image's `QW QX QY QZ TX TY TZ` is the world-to-camera transform, camera axes
OpenCV (x right, y down, z forward); the reader inverts it: R_c2w = R^T, centre = -R^T t.

Frames are sorted by image name. `appearance_ids` are the COLMAP image ids (the NeRF-W
embedding row, see nerf_pl). Split: every 8th frame from the first is "test", the rest
"train" (LLFF's `llffhold=8`). `metric_scale` is None: COLMAP's scale is arbitrary.

A folder that also holds `poses_bounds.npy` is left to the LLFF reader (LLFF keeps its
COLMAP model beside it); `load_scene(path, format="colmap")` still reads the model.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from lens_core.cameras import Distortion, Intrinsics, invert_pose, make_pose, quaternion_to_matrix
from lens_core.datasets.errors import SceneFormatError
from lens_core.datasets.images import ImageFiles, image_size
from lens_core.datasets.llff import POSES_FILE, holdout_split
from lens_core.datasets.scene import Scene

FORMAT = "colmap"

CAMERA_MODELS: dict[int, tuple[str, int]] = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
"""COLMAP model id -> (name, number of parameters), from COLMAP's camera model list."""
MODEL_IDS = {name: model_id for model_id, (name, _) in CAMERA_MODELS.items()}
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


@dataclass(frozen=True)
class ColmapImage:
    """One registered image of a COLMAP model, with where it was read (for error messages)."""

    image_id: int
    """COLMAP image id."""
    qvec: tuple[float, float, float, float]
    """World-to-camera rotation as a quaternion (w, x, y, z)."""
    tvec: tuple[float, float, float]
    """World-to-camera translation."""
    camera_id: int
    """Id of the camera in cameras.txt/bin."""
    name: str
    """Image file name relative to the image folder."""
    source: Path
    """images.txt or images.bin."""
    line: int | None
    """1-based line in images.txt; None for binary."""
    record: str
    """"" for text; "image record K (byte B): " for binary."""

    def error(self, problem: str) -> SceneFormatError:
        return SceneFormatError(self.source, f"{self.record}{problem}", line=self.line)


def colmap_intrinsics(camera_id: int, model: str, width: int, height: int, params: Sequence[float]) -> Intrinsics:
    """A COLMAP camera as Intrinsics; ValueError naming the camera for unsupported models."""
    p = [float(v) for v in params]
    if model == "SIMPLE_PINHOLE":  # f, cx, cy
        return Intrinsics(width, height, p[0], p[0], p[1], p[2])
    if model == "PINHOLE":  # fx, fy, cx, cy
        return Intrinsics(width, height, p[0], p[1], p[2], p[3])
    if model == "SIMPLE_RADIAL":  # f, cx, cy, k
        return Intrinsics(width, height, p[0], p[0], p[1], p[2], Distortion(k1=p[3]))
    if model == "RADIAL":  # f, cx, cy, k1, k2
        return Intrinsics(width, height, p[0], p[0], p[1], p[2], Distortion(k1=p[3], k2=p[4]))
    if model == "OPENCV":  # fx, fy, cx, cy, k1, k2, p1, p2
        return Intrinsics(width, height, p[0], p[1], p[2], p[3], Distortion(p[4], p[5], p[6], p[7]))
    if model == "FULL_OPENCV":  # fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6
        if any(p[9:12]):
            raise ValueError(
                f"camera {camera_id}: FULL_OPENCV with rational coefficients k4, k5, k6 = {p[9:12]} is not supported "
                "(only k1, k2, p1, p2, k3)"
            )
        return Intrinsics(width, height, p[0], p[1], p[2], p[3], Distortion(p[4], p[5], p[6], p[7], p[8]))
    supported = ", ".join(SUPPORTED_MODELS)
    raise ValueError(f"camera {camera_id}: camera model {model} is not supported (supported: {supported})")


# ---------------------------------------------------------------- text models


def _numbered_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneFormatError(path, f"cannot read: {exc}") from None


def _is_data(line: str) -> bool:
    stripped = line.strip()
    return bool(stripped) and not stripped.startswith("#")


def read_cameras_text(path: Path) -> dict[int, Intrinsics]:
    """cameras.txt: one `CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]` line per camera."""
    cameras: dict[int, Intrinsics] = {}
    for lineno, line in enumerate(_numbered_lines(path), start=1):
        if not _is_data(line):
            continue
        fields = line.split()
        if len(fields) < 4:
            problem = f"expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {len(fields)} fields"
            raise SceneFormatError(path, problem, lineno)
        try:
            camera_id, width, height = int(fields[0]), int(fields[2]), int(fields[3])
            params = [float(v) for v in fields[4:]]
        except ValueError as exc:
            raise SceneFormatError(path, f"not a number: {exc}", lineno) from None
        model = fields[1]
        if model not in MODEL_IDS:
            raise SceneFormatError(path, f"camera {camera_id}: unknown camera model {model!r}", lineno)
        expected = CAMERA_MODELS[MODEL_IDS[model]][1]
        if len(params) != expected:
            raise SceneFormatError(
                path, f"camera {camera_id}: model {model} has {expected} parameters, got {len(params)}", lineno
            )
        if camera_id in cameras:
            raise SceneFormatError(path, f"camera {camera_id}: duplicate camera id", lineno)
        try:
            cameras[camera_id] = colmap_intrinsics(camera_id, model, width, height, params)
        except ValueError as exc:
            raise SceneFormatError(path, str(exc), lineno) from None
    return cameras


def _check_pose_numbers(qvec: Sequence[float], tvec: Sequence[float]) -> str | None:
    if not np.all(np.isfinite(qvec)) or not np.all(np.isfinite(tvec)):
        return "pose has NaN or infinite values"
    if np.linalg.norm(qvec) < 1e-12:
        return "quaternion QW QX QY QZ is zero"
    return None


def read_images_text(path: Path) -> list[ColmapImage]:
    """images.txt: per image a `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` line, then its 2D points line."""
    lines = _numbered_lines(path)
    images: list[ColmapImage] = []
    index = 0
    while index < len(lines):
        if not _is_data(lines[index]):
            index += 1
            continue
        lineno = index + 1
        fields = lines[index].split(maxsplit=9)
        if len(fields) != 10:
            raise SceneFormatError(
                path, f"expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {len(fields)} fields", lineno
            )
        try:
            image_id, camera_id = int(fields[0]), int(fields[8])
            qvec = tuple(float(v) for v in fields[1:5])
            tvec = tuple(float(v) for v in fields[5:8])
        except ValueError as exc:
            raise SceneFormatError(path, f"not a number: {exc}", lineno) from None
        problem = _check_pose_numbers(qvec, tvec)
        if problem:
            raise SceneFormatError(path, f"image {image_id}: {problem}", lineno)
        # The points line may be empty (or missing at the end of the file); it holds (X, Y, POINT3D_ID) triples.
        points = lines[index + 1].split() if index + 1 < len(lines) else []
        if len(points) % 3:
            raise SceneFormatError(
                path,
                f"expected the 2D points of image {image_id} as X Y POINT3D_ID triples, got {len(points)} values "
                "(is its points line missing?)",
                lineno + 1,
            )
        images.append(ColmapImage(image_id, qvec, tvec, camera_id, fields[9].strip(), path, lineno, ""))
        index += 2
    return images


# -------------------------------------------------------------- binary models


class _BinaryReader:
    """Little-endian struct reads from a file that raise SceneFormatError with the byte offset when truncated."""

    def __init__(self, file: BinaryIO, path: Path) -> None:
        self.file = file
        self.path = path
        self.size = path.stat().st_size

    @property
    def offset(self) -> int:
        return self.file.tell()

    def _truncated(self, what: str, needed: int) -> SceneFormatError:
        return SceneFormatError(
            self.path,
            f"truncated: {what} needs {needed} bytes at byte offset {self.offset}, "
            f"but the file ends at byte {self.size}",
        )

    def unpack(self, fmt: str, what: str) -> tuple:
        fmt = "<" + fmt
        needed = struct.calcsize(fmt)
        data = self.file.read(needed)
        if len(data) < needed:
            self.file.seek(-len(data), 1)
            raise self._truncated(what, needed)
        return struct.unpack(fmt, data)

    def skip(self, count: int, what: str) -> None:
        if self.offset + count > self.size:
            raise self._truncated(what, count)
        self.file.seek(count, 1)

    def name(self, what: str) -> str:
        start = self.offset
        chunks = bytearray()
        while True:
            byte = self.file.read(1)
            if not byte:
                self.file.seek(start)
                raise SceneFormatError(self.path, f"truncated: {what} at byte offset {start} has no terminating NUL")
            if byte == b"\x00":
                break
            chunks += byte
        try:
            return chunks.decode("utf-8")
        except UnicodeDecodeError:
            raise SceneFormatError(self.path, f"{what} at byte offset {start} is not UTF-8") from None

    def expect_end(self, what: str) -> None:
        if self.offset != self.size:
            extra = self.size - self.offset
            problem = f"{extra} unexpected bytes after the last {what}, at byte offset {self.offset}"
            raise SceneFormatError(self.path, problem)


def _open_binary(path: Path) -> BinaryIO:
    try:
        return path.open("rb")
    except OSError as exc:
        raise SceneFormatError(path, f"cannot read: {exc}") from None


def read_cameras_binary(path: Path) -> dict[int, Intrinsics]:
    """cameras.bin: uint64 count, then per camera int32 id, int32 model, uint64 width, uint64 height, double params."""
    cameras: dict[int, Intrinsics] = {}
    with _open_binary(path) as file:
        reader = _BinaryReader(file, path)
        (count,) = reader.unpack("Q", "the camera count")
        for k in range(1, count + 1):
            start = reader.offset
            record = f"camera record {k} of {count} (byte {start})"
            camera_id, model_id, width, height = reader.unpack("iiQQ", record)
            if model_id not in CAMERA_MODELS:
                raise SceneFormatError(path, f"{record}: camera {camera_id}: unknown camera model id {model_id}")
            model, n_params = CAMERA_MODELS[model_id]
            params = reader.unpack(f"{n_params}d", f"{record}: the {n_params} parameters of {model}")
            if camera_id in cameras:
                raise SceneFormatError(path, f"{record}: camera {camera_id}: duplicate camera id")
            try:
                cameras[camera_id] = colmap_intrinsics(camera_id, model, width, height, params)
            except ValueError as exc:
                raise SceneFormatError(path, f"{record}: {exc}") from None
        reader.expect_end("camera record")
    return cameras


def read_images_binary(path: Path) -> list[ColmapImage]:
    """images.bin: uint64 count, then per image int32 id, double qvec[4], tvec[3], int32 camera id,
    NUL-terminated name, uint64 point count, (double x, double y, int64 point3D id) per point."""
    images: list[ColmapImage] = []
    with _open_binary(path) as file:
        reader = _BinaryReader(file, path)
        (count,) = reader.unpack("Q", "the image count")
        for k in range(1, count + 1):
            record = f"image record {k} of {count} (byte {reader.offset}): "
            image_id, qw, qx, qy, qz, tx, ty, tz, camera_id = reader.unpack("i7di", record + "the pose")
            name = reader.name(record + "the image name")
            (n_points,) = reader.unpack("Q", record + "the 2D point count")
            reader.skip(24 * n_points, record + f"{n_points} 2D points")
            problem = _check_pose_numbers((qw, qx, qy, qz), (tx, ty, tz))
            if problem:
                raise SceneFormatError(path, f"{record}image {image_id}: {problem}")
            images.append(ColmapImage(image_id, (qw, qx, qy, qz), (tx, ty, tz), camera_id, name, path, None, record))
        reader.expect_end("image record")
    return images


# ------------------------------------------------------------- scene reading


def _model_kind(folder: Path) -> str | None:
    for ext in ("bin", "txt"):
        if (folder / f"cameras.{ext}").is_file() and (folder / f"images.{ext}").is_file():
            return ext
    return None


def find_model(path: Path) -> tuple[Path, str, Path]:
    """(model folder, "bin" or "txt", scene root) for a scene folder or model folder."""
    path = Path(path)
    for folder in (path / "sparse" / "0", path / "sparse", path):
        kind = _model_kind(folder)
        if kind is None:
            continue
        if folder != path:
            return folder, kind, path
        if path.parent.name == "sparse":
            return folder, kind, path.parent.parent
        if path.name == "sparse":
            return folder, kind, path.parent
        return folder, kind, path
    raise SceneFormatError(
        path,
        "no COLMAP model: expected cameras.bin + images.bin or cameras.txt + images.txt in sparse/0/, sparse/ "
        "or the folder itself",
    )


def detect(path: Path) -> bool:
    """A folder with a COLMAP model in sparse/0/, sparse/ or itself (and no LLFF poses_bounds.npy)."""
    path = Path(path)
    if not path.is_dir() or (path / POSES_FILE).is_file():
        return False
    return any(_model_kind(folder) for folder in (path / "sparse" / "0", path / "sparse", path))


def _check_images(images: list[ColmapImage], cameras: dict[int, Intrinsics], folder: Path) -> list[Path]:
    files, ids, names = [], set(), set()
    for image in images:
        if image.camera_id not in cameras:
            raise image.error(f"image {image.image_id}: camera {image.camera_id} is not in the cameras file")
        if image.image_id in ids:
            raise image.error(f"image {image.image_id}: duplicate image id")
        if image.name in names:
            raise image.error(f"image {image.image_id}: duplicate image name {image.name!r}")
        ids.add(image.image_id)
        names.add(image.name)
        file = folder / image.name
        if not file.is_file():
            raise image.error(f"image {image.image_id} ({image.name!r}): image file {file} does not exist")
        files.append(file)
    return files


def _fit_to_images(
    images: list[ColmapImage], files: list[Path], cameras: dict[int, Intrinsics]
) -> dict[int, Intrinsics]:
    """Scale each camera to the size of the first image that uses it (one header read per camera)."""
    fitted: dict[int, Intrinsics] = {}
    for image, file in zip(images, files, strict=True):
        if image.camera_id in fitted:
            continue
        try:
            width, height = image_size(file)
        except OSError as exc:
            raise SceneFormatError(file, f"cannot read image: {exc}") from None
        camera = cameras[image.camera_id]
        same_size = (width, height) == (camera.width, camera.height)
        fitted[image.camera_id] = camera if same_size else camera.resized(width, height)
    return fitted


def _relative_name(file: Path, root: Path) -> str:
    return file.relative_to(root).as_posix() if file.is_relative_to(root) else str(file)


def read(path: Path, *, image_folder: str | Path | None = None) -> Scene:
    """Read a COLMAP model; `image_folder` (absolute, or relative to the scene root) overrides `images/`."""
    model, kind, root = find_model(Path(path))
    if kind == "bin":
        cameras, images = read_cameras_binary(model / "cameras.bin"), read_images_binary(model / "images.bin")
    else:
        cameras, images = read_cameras_text(model / "cameras.txt"), read_images_text(model / "images.txt")
    if not images:
        raise SceneFormatError(model / f"images.{kind}", "the model has no registered images")
    folder = root / (image_folder if image_folder is not None else "images")
    if not folder.is_dir():
        raise SceneFormatError(folder, f"image folder does not exist (the images of the model in {model})")
    images = sorted(images, key=lambda image: image.name)
    files = _check_images(images, cameras, folder)
    fitted = _fit_to_images(images, files, cameras)

    world_to_camera = make_pose(
        quaternion_to_matrix(np.array([image.qvec for image in images])),  # (N, 3, 3)
        np.array([image.tvec for image in images]),  # (N, 3)
    )
    return Scene(
        name=root.resolve().name,
        poses=invert_pose(world_to_camera),  # c2w: R^T, -R^T t
        intrinsics=tuple(fitted[image.camera_id] for image in images),
        split=holdout_split(len(images)),
        images=ImageFiles(files),
        image_names=tuple(_relative_name(file, root) for file in files),
        appearance_ids=np.array([image.image_id for image in images], dtype=np.int64),
        source_format=FORMAT,
        metric_scale=None,
        root=root,
    )


def read_downscaled(path: Path, factor: int) -> Scene | None:
    """The model's images read from the `images_{factor}` folder beside `images/` (nerfstudio's and LLFF's
    layout for pre-shrunk copies), or None without one."""
    _, _, root = find_model(Path(path))
    folder = f"images_{factor}"
    return read(path, image_folder=folder) if (root / folder).is_dir() else None
