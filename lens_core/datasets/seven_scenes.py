"""Microsoft 7-Scenes reader (Shotton et al., CVPR 2013: "Scene Coordinate Regression Forests").

Layout of one scene folder:

    TrainSplit.txt, TestSplit.txt   one `sequenceN` per line -> folder seq-0N (blank lines ignored)
    camera-intrinsics.txt           optional 3x3 K of the depth camera (upstream 7-Scenes lacks it)
    seq-XX/frame-XXXXXX.color.png   RGB frames
    seq-XX/frame-XXXXXX.pose.txt    4x4 camera-to-world in metres, OpenCV camera axes
    seq-XX/frame-XXXXXX.depth.png   optional Kinect depth, uint16 millimetres, 0 and 65535 = no value

Two cameras. The colour frames come from the Kinect's RGB camera, fx = fy = 525, cx = 320,
cy = 240 at 640x480 (the value DSAC*, ACE and the 7-Scenes pseudo ground-truth study use),
rescaled when the images have another size; its size is read from the header of the first colour
frame, and all frames of a scene share it. The depth frames come from the infrared camera, fx =
fy = 585 (Microsoft's dataset page gives this one), or the K in `camera-intrinsics.txt`, which is
where andyzeng/tsdf-fusion-python, whose folders carry the file, reads the depth camera from. Depth
maps are registered into the colour camera as they load (lens_core.datasets.depth), with the
Kinect's depth-to-colour calibration below. Measured on the redkitchen subset: NeRF-W (fast preset,
quarter size, 200 steps) reached 20.5 dB on training views and 16.7 dB on held-out ones with the
colour frames at 525 px, against 19.3 and 16.0 dB at 585 px and 20.4 and 16.6 dB at 500 px.

Frame order: train sequences then test sequences, each in ascending sequence number,
frames in ascending frame number. A missing split file means an empty split.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lens_core.cameras import Intrinsics
from lens_core.cameras.rotations import is_rotation
from lens_core.datasets.depth import DepthFiles, DepthRegistration
from lens_core.datasets.errors import SceneFormatError
from lens_core.datasets.images import ImageFiles
from lens_core.datasets.reading import checked_image_size, parse_number, read_lines
from lens_core.datasets.scene import Scene

FORMAT = "7scenes"

SPLIT_FILES = (("train", "TrainSplit.txt"), ("test", "TestSplit.txt"))
INTRINSICS_FILE = "camera-intrinsics.txt"
DEPTH_UNITS_PER_METRE = 1000.0
"""7-Scenes depth PNGs hold millimetres."""
DEPTH_INVALID = (0, 65535)
"""Depth values that mean "no measurement"."""
COLOUR_INTRINSICS = Intrinsics(width=640, height=480, fx=525.0, fy=525.0, cx=320.0, cy=240.0)
"""The Kinect's RGB camera at its native 640x480 (the colour frames)."""
DEPTH_INTRINSICS = Intrinsics(width=640, height=480, fx=585.0, fy=585.0, cx=320.0, cy=240.0)
"""The Kinect's infrared depth camera at 640x480 (the depth frames), unless camera-intrinsics.txt gives another."""
DEPTH_TO_COLOUR = np.array([
    [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03, -2.5558943178152542e-02],
    [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03, 1.0109636268061706e-04],
    [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01, 2.0318321729487039e-03],
    [0.0, 0.0, 0.0, 1.0],
])
"""Depth-camera to colour-camera transform of a Kinect v1 (metres), the LIRIS activities dataset's calibration
(projet.liris.cnrs.fr/voir/activities-dataset/kinect-calibration.html), as DSAC* and ACE register 7-Scenes depth."""

_SEQUENCE_LINE = re.compile(r"sequence(\d+)", re.IGNORECASE)
_FRAME_FILE = re.compile(r"frame-(\d+)\.(color\.png|pose\.txt)")


def detect(path: Path) -> bool:
    """A folder with a 7-Scenes split file and at least one `seq-XX` folder."""
    path = Path(path)
    if not path.is_dir():
        return False
    has_split = any((path / name).is_file() for _, name in SPLIT_FILES)
    return has_split and any(p.is_dir() for p in path.glob("seq-*"))


def read(path: Path) -> Scene:
    """Read a 7-Scenes scene folder (see the module docstring for the layout and order)."""
    root = Path(path)
    if not root.is_dir():
        raise SceneFormatError(root, "7-Scenes scene folder missing")
    sequences = read_split_files(root)
    names: list[str] = []
    poses: list[np.ndarray] = []
    split: list[str] = []
    for split_name, sequence_folder in sequences:
        for frame_id in list_frames(sequence_folder):
            stem = sequence_folder / f"frame-{frame_id}"
            poses.append(read_pose_file(Path(f"{stem}.pose.txt")))
            names.append(f"{sequence_folder.name}/frame-{frame_id}.color.png")
            split.append(split_name)
    if not names:
        raise SceneFormatError(root, "no frames: the split files list no sequences")
    image_paths = [root / name for name in names]
    width, height = checked_image_size(image_paths[0])
    intrinsics = COLOUR_INTRINSICS.resized(width, height)
    depth_camera = read_depth_intrinsics(root)
    depth_paths = [p.with_name(p.name.replace(".color.png", ".depth.png")) for p in image_paths]
    depths = None
    if all(p.is_file() for p in depth_paths):
        registration = DepthRegistration(depth_camera, COLOUR_INTRINSICS, DEPTH_TO_COLOUR)
        depths = DepthFiles(depth_paths, DEPTH_UNITS_PER_METRE, DEPTH_INVALID, registration=registration)
    return Scene(
        name=root.name,
        poses=np.stack(poses),  # (N, 4, 4)
        intrinsics=(intrinsics,) * len(names),
        split=split,
        images=ImageFiles(image_paths),
        image_names=names,
        source_format=FORMAT,
        metric_scale=1.0,
        root=root,
        depths=depths,
    )


def read_split_files(root: Path) -> list[tuple[str, Path]]:
    """(split, sequence folder) pairs: train then test, ascending sequence number."""
    out: list[tuple[str, Path]] = []
    seen: dict[int, str] = {}
    for split_name, file_name in SPLIT_FILES:
        split_path = root / file_name
        if not split_path.is_file():
            continue
        numbers: list[int] = []
        for line_no, line in enumerate(read_lines(split_path), start=1):
            token = line.strip()
            if not token:
                continue
            match = _SEQUENCE_LINE.fullmatch(token)
            if match is None:
                raise SceneFormatError(split_path, f"expected 'sequenceN', got {token!r}", line_no)
            number = int(match.group(1))
            if number in seen:
                problem = f"sequence {token!r} is listed twice (also in {seen[number]})"
                raise SceneFormatError(split_path, problem, line_no)
            if not (root / f"seq-{number:02d}").is_dir():
                problem = f"unknown sequence {token!r}: folder seq-{number:02d} missing"
                raise SceneFormatError(split_path, problem, line_no)
            seen[number] = file_name
            numbers.append(number)
        out.extend((split_name, root / f"seq-{n:02d}") for n in sorted(numbers))
    return out


def list_frames(sequence_folder: Path) -> list[str]:
    """Frame ids ("000000", ...) in ascending order; each must have a colour image and a pose."""
    kinds: dict[str, set[str]] = {}
    for entry in sequence_folder.iterdir():
        match = _FRAME_FILE.fullmatch(entry.name)
        if match is not None:
            kinds.setdefault(match.group(1), set()).add(match.group(2))
    if not kinds:
        raise SceneFormatError(sequence_folder, "no frames (frame-XXXXXX.color.png + frame-XXXXXX.pose.txt)")
    frame_ids = sorted(kinds, key=int)
    for frame_id in frame_ids:
        if "color.png" not in kinds[frame_id]:
            raise SceneFormatError(sequence_folder / f"frame-{frame_id}.color.png", "image file missing")
        if "pose.txt" not in kinds[frame_id]:
            raise SceneFormatError(sequence_folder / f"frame-{frame_id}.pose.txt", "pose file missing")
    return frame_ids


def read_pose_file(path: Path) -> np.ndarray:
    """A 4x4 rigid camera-to-world pose from a 7-Scenes `.pose.txt`."""
    pose, lines = read_matrix_txt(path, 4, 4, "pose")
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise SceneFormatError(path, f"last row of pose must be 0 0 0 1, got {pose[3].tolist()}", lines[3])
    if not is_rotation(pose[:3, :3], atol=1e-3):
        raise SceneFormatError(path, "rotation part of pose is not orthonormal with det +1", lines[0])
    return pose


def read_depth_intrinsics(root: Path) -> Intrinsics:
    """The depth camera at 640x480: `camera-intrinsics.txt` when present, else the Kinect's nominal one."""
    k_path = root / INTRINSICS_FILE
    if not k_path.is_file():
        return DEPTH_INTRINSICS
    K, lines = read_matrix_txt(k_path, 3, 3, "intrinsics matrix")
    if abs(K[0, 1]) > 1e-9:
        raise SceneFormatError(k_path, f"skew K[0][1] = {K[0, 1]} is not supported", lines[0])
    if not (np.allclose(K[1, 0], 0.0) and np.allclose(K[2], [0.0, 0.0, 1.0])):
        raise SceneFormatError(k_path, "expected K = [fx 0 cx; 0 fy cy; 0 0 1]")
    try:
        return Intrinsics(DEPTH_INTRINSICS.width, DEPTH_INTRINSICS.height, fx=K[0, 0], fy=K[1, 1], cx=K[0, 2],
                          cy=K[1, 2])
    except ValueError as exc:
        raise SceneFormatError(k_path, str(exc)) from None


def read_matrix_txt(path: Path, rows: int, cols: int, what: str) -> tuple[np.ndarray, list[int]]:
    """A rows x cols matrix written one row per non-blank line; returns it and each row's line number."""
    values: list[list[float]] = []
    line_numbers: list[int] = []
    for line_no, line in enumerate(read_lines(path), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(values) == rows:
            raise SceneFormatError(path, f"expected {rows}x{cols} matrix, got more than {rows} rows", line_no)
        if len(tokens) != cols:
            raise SceneFormatError(
                path, f"expected {rows}x{cols} matrix, got {len(tokens)} values in row {len(values) + 1}", line_no
            )
        values.append([parse_number(token, path, line_no, what) for token in tokens])
        line_numbers.append(line_no)
    if len(values) < rows:
        raise SceneFormatError(path, f"expected {rows}x{cols} matrix, got {len(values)} rows")
    return np.array(values, dtype=np.float64), line_numbers
