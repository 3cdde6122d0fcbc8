"""Cambridge Landmarks reader and writer (Kendall et al., ICCV 2015: "PoseNet").

A scene folder holds `dataset_train.txt` and `dataset_test.txt` (this project also reads
and writes `dataset_val.txt`). Each file has 3 header lines, then one frame per line:

    seq1/frame00001.png X Y Z W P Q R

XYZ is the camera centre in world coordinates and WPQR the world-to-camera rotation as a
quaternion, w first (VisualSFM convention). So the camera-to-world pose is
R_c2w = R(q)^T, t = XYZ. VisualSFM cameras look down +z with y down: OpenCV axes already.

The pose files carry no intrinsics. In order of precedence, the camera comes from:
1. an optional `intrinsics.json` beside them, in the `Intrinsics.to_dict` layout ({"width",
   "height", "fx", "fy", "cx", "cy"}, optional "distortion"), at its stated size, shared by
   every frame (a user's override);
2. `reconstruction.nvm`, the VisualSFM model that the dataset ships (see `nvm.py`): per image,
   its focal length and radial distortion, principal point at the image centre. Its pixels are
   those of the dataset's 1920x1080 frames (or of the `FixedK` header when the model has one),
   so a downscaled copy of the images scales the focal with them. A frame that the model lacks
   gets the PoseNet convention below, with a warning;
3. the PoseNet convention: f = 1670.48 px at 1920 px wide, principal point at the image centre.
Every camera is rescaled to the image size, read from the header of the first image (the
frames of a Cambridge scene share one size). Frames keep their file order, train first.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from lens_core.cameras import Intrinsics, check_poses, matrix_to_quaternion, quaternion_to_matrix
from lens_core.datasets.errors import SceneFormatError
from lens_core.datasets.images import ImageFiles
from lens_core.datasets.nvm import image_key, opencv_distortion, read_nvm_cameras
from lens_core.datasets.reading import checked_image_size, parse_number, read_lines
from lens_core.datasets.scene import SPLITS, Scene

FORMAT = "cambridge"

SPLIT_FILES = tuple((split, f"dataset_{split}.txt") for split in SPLITS)
INTRINSICS_FILE = "intrinsics.json"
NVM_FILE = "reconstruction.nvm"
HEADER_LINES = ("Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", "")
"""The 3 header lines of the Cambridge Landmarks pose files."""
# PoseNet-convention focal length of the Cambridge Landmarks images: DEFAULT_FOCAL_PX pixels
# at DEFAULT_FOCAL_WIDTH pixels wide (the frames are 1920x1080).
DEFAULT_FOCAL_PX = 1670.48
DEFAULT_FOCAL_WIDTH = 1920
NVM_IMAGE_SIZE = (1920, 1080)
"""(width, height) of the frames that Cambridge Landmarks' `reconstruction.nvm` was computed from."""


def detect(path: Path) -> bool:
    """A folder with a `dataset_train.txt` or `dataset_test.txt`."""
    path = Path(path)
    return path.is_dir() and any((path / name).is_file() for split, name in SPLIT_FILES if split != "val")


def read(path: Path) -> Scene:
    """Read a Cambridge Landmarks scene folder (see the module docstring)."""
    root = Path(path)
    if not root.is_dir():
        raise SceneFormatError(root, "Cambridge Landmarks scene folder missing")
    names: list[str] = []
    poses: list[np.ndarray] = []
    split: list[str] = []
    first_line: dict[str, tuple[Path, int]] = {}
    for split_name, file_name in SPLIT_FILES:
        txt_path = root / file_name
        if not txt_path.is_file():
            continue
        for line_no, name, pose in read_pose_lines(txt_path):
            if name in first_line:
                where, at = first_line[name]
                raise SceneFormatError(txt_path, f"image {name!r} is listed twice (also {where.name}:{at})", line_no)
            if not (root / name).is_file():
                raise SceneFormatError(txt_path, f"image file missing: {root / name}", line_no)
            first_line[name] = (txt_path, line_no)
            names.append(name)
            poses.append(pose)
            split.append(split_name)
    if not names:
        raise SceneFormatError(root, "no frames in dataset_train.txt / dataset_test.txt")
    image_paths = [root / name for name in names]
    return Scene(
        name=root.name,
        poses=np.stack(poses),  # (N, 4, 4)
        intrinsics=read_intrinsics(root, image_paths[0], names),
        split=split,
        images=ImageFiles(image_paths),
        image_names=names,
        source_format=FORMAT,
        metric_scale=1.0,
        root=root,
    )


def read_pose_lines(path: Path) -> list[tuple[int, str, np.ndarray]]:
    """(line number, image name, 4x4 OpenCV camera-to-world) for each frame line of a pose file."""
    lines = read_lines(path)
    for line_no, line in enumerate(lines[: len(HEADER_LINES)], start=1):
        if _looks_like_frame(line):
            raise SceneFormatError(
                path, f"expected {len(HEADER_LINES)} header lines before the frames, got a frame line", line_no
            )
    out = []
    for line_no, line in enumerate(lines[len(HEADER_LINES) :], start=len(HEADER_LINES) + 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 8:
            raise SceneFormatError(path, f"expected 8 fields (ImageFile X Y Z W P Q R), got {len(fields)}", line_no)
        numbers = [parse_number(token, path, line_no, "pose") for token in fields[1:]]
        centre, quaternion = np.array(numbers[:3]), np.array(numbers[3:])
        if np.linalg.norm(quaternion) < 1e-6:
            raise SceneFormatError(path, f"zero quaternion {quaternion.tolist()}", line_no)
        out.append((line_no, fields[0], cambridge_to_pose(centre, quaternion)))
    return out


def cambridge_to_pose(centre: np.ndarray, quaternion_w2c: np.ndarray) -> np.ndarray:
    """Camera centre (3,) and world-to-camera quaternion (4,) w first -> (4, 4) camera-to-world."""
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(quaternion_w2c).T  # R_c2w = R_w2c^T
    pose[:3, 3] = centre
    return pose


def pose_to_cambridge(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) camera-to-world -> (N, 3) camera centres and (N, 4) world-to-camera quaternions, w >= 0."""
    c2w = np.asarray(c2w, dtype=np.float64)
    return c2w[:, :3, 3], matrix_to_quaternion(np.swapaxes(c2w[:, :3, :3], -1, -2))


def read_intrinsics(root: Path, first_image: Path, names: Sequence[str]) -> tuple[Intrinsics, ...]:
    """One camera per frame, at the size of the first image (see the module docstring for the sources)."""
    width, height = checked_image_size(first_image)
    if (root / INTRINSICS_FILE).is_file():
        return (read_intrinsics_json(root / INTRINSICS_FILE, width, height),) * len(names)
    default = _posenet_camera(width, height)
    if not (root / NVM_FILE).is_file():
        return (default,) * len(names)
    return nvm_intrinsics(root / NVM_FILE, names, width, height, default)


def _posenet_camera(width: int, height: int) -> Intrinsics:
    focal = DEFAULT_FOCAL_PX * width / DEFAULT_FOCAL_WIDTH
    return Intrinsics(width, height, fx=focal, fy=focal, cx=width / 2, cy=height / 2)


def nvm_intrinsics(
    nvm_path: Path, names: Sequence[str], width: int, height: int, default: Intrinsics
) -> tuple[Intrinsics, ...]:
    """Per-frame cameras from a VisualSFM model, rescaled from the model's frame size to (width, height)."""
    cameras, fixed_k = read_nvm_cameras(nvm_path)
    by_key = {image_key(camera.name): camera for camera in cameras}
    if fixed_k is None:
        model_width, model_height = NVM_IMAGE_SIZE
    else:
        model_width, model_height = 2 * fixed_k[1], 2 * fixed_k[3]
    half_diagonal = 0.5 * float(np.hypot(model_width, model_height))
    out, missing = [], []
    for name in names:
        camera = by_key.get(image_key(name))
        if camera is None:
            missing.append(name)
            out.append(default)
            continue
        try:
            distortion = opencv_distortion(camera.radial_k, camera.focal_px, half_diagonal)
        except ValueError as exc:
            raise SceneFormatError(nvm_path, f"camera {camera.name}: {exc}") from None
        model_camera = Intrinsics(
            round(model_width), round(model_height), fx=camera.focal_px, fy=camera.focal_px,
            cx=model_width / 2, cy=model_height / 2, distortion=distortion,
        )
        out.append(model_camera.resized(width, height))
    if missing:
        warnings.warn(
            f"{nvm_path}: {len(missing)} of {len(names)} frames are not in the model (first: {missing[0]}); "
            f"they use the PoseNet default focal length", stacklevel=3,
        )
    return tuple(out)


def read_intrinsics_json(json_path: Path, width: int, height: int) -> Intrinsics:
    """The camera of `intrinsics.json`, rescaled to (width, height)."""
    text = "\n".join(read_lines(json_path))
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SceneFormatError(json_path, f"invalid JSON: {exc.msg}", exc.lineno) from None
    if not isinstance(data, dict):
        raise SceneFormatError(json_path, f"expected a JSON object, got {type(data).__name__}")
    missing = [key for key in ("width", "height", "fx", "fy", "cx", "cy") if key not in data]
    if missing:
        raise SceneFormatError(json_path, f"missing key(s) {missing}")
    try:
        return Intrinsics.from_dict(data).resized(width, height)
    except (TypeError, ValueError) as exc:
        raise SceneFormatError(json_path, str(exc)) from None


def write_cambridge_txt(path: str | Path, image_names: Sequence[str], poses: np.ndarray) -> Path:
    """Write one Cambridge Landmarks pose file: 3 header lines, then `name X Y Z W P Q R` per frame.

    `poses` are (N, 4, 4) camera-to-world in OpenCV axes; no images are needed. Numbers have
    9 decimals (nanometres for metric centres). Returns the path written.
    """
    path = Path(path)
    try:
        c2w = check_poses(poses, "poses")
    except ValueError as exc:
        raise ValueError(f"write_cambridge_txt: {exc}") from None
    names = [str(name) for name in image_names]
    if len(names) != len(c2w):
        raise ValueError(f"write_cambridge_txt: {len(names)} image names for {len(c2w)} poses")
    for index, name in enumerate(names):
        if len(name.split()) != 1 or name != name.strip():
            raise ValueError(f"write_cambridge_txt: image_names[{index}] = {name!r} is empty or has whitespace")
    centres, quaternions = pose_to_cambridge(c2w)
    lines = list(HEADER_LINES)
    for name, centre, quaternion in zip(names, centres, quaternions, strict=True):
        numbers = np.round(np.concatenate([centre, quaternion]), 9) + 0.0  # + 0.0 turns -0.0 into 0.0
        lines.append(" ".join([name, *(f"{value:.9f}" for value in numbers)]))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_cambridge(scene: Scene, folder: str | Path) -> list[Path]:
    """Write a scene's poses as `dataset_{split}.txt` files in `folder` (images are not copied).

    One file per split that has frames. When every frame shares one camera, `intrinsics.json`
    is written too, so that `read(folder)` gives the scene back once the images are there.
    Returns the paths written.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for split_name, file_name in SPLIT_FILES:
        indices = scene.indices(split_name)
        if len(indices):
            names = [scene.image_names[i] for i in indices]
            written.append(write_cambridge_txt(folder / file_name, names, scene.poses[indices]))
    if len(set(scene.intrinsics)) == 1:
        json_path = folder / INTRINSICS_FILE
        json_path.write_text(json.dumps(scene.intrinsics[0].to_dict(), indent=2) + "\n", encoding="utf-8")
        written.append(json_path)
    return written


def _looks_like_frame(line: str) -> bool:
    fields = line.split()
    if len(fields) != 8:
        return False
    try:
        [float(token) for token in fields[1:]]
    except ValueError:
        return False
    return True
