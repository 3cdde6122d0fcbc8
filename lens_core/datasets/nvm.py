"""VisualSFM `.nvm` models (Wu, "VisualSFM", 2011): the cameras, as Cambridge Landmarks ships them.

An NVM_V3 file reads, after an optional `NVM_V3 FixedK fx cx fy cy` header and blank lines:

    <number of cameras>
    <file name> <focal length> <qw qx qy qz> <cx cy cz> <radial distortion> 0
    ...
    <number of points>
    ...

The quaternion is the world-to-camera rotation (w first), the centre is in world
coordinates, and VisualSFM's camera looks down +z with y down (OpenCV axes). The principal
point is the image centre. The single radial coefficient k maps a measured (distorted)
point, relative to the principal point in pixels, to its undistorted position:

    x_u = x_d * (1 + k * r_d^2),   r_d^2 = x_d^2 + y_d^2   (VisualSFM documentation, "NVM format").

Only the camera block of the first model is read, line by line, so a 100 MB point cloud is
never loaded. `opencv_distortion` turns k into the forward OpenCV model that `Intrinsics`
uses.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from lens_core.cameras import Distortion
from lens_core.datasets.errors import SceneFormatError
from lens_core.datasets.reading import parse_number

MAGIC = "NVM_V3"
CAMERA_FIELDS = 11
"""Fields of a camera line: name, focal, 4 quaternion, 3 centre, radial distortion, 0."""
DISTORTION_SAMPLES = 64
"""Radii at which the OpenCV fit of VisualSFM's distortion is matched."""


@dataclass(frozen=True)
class NvmCamera:
    """One camera of an NVM model, in the file's own pixel units."""

    name: str
    """Image file name as written in the model (relative, forward slashes)."""
    focal_px: float
    """Focal length in pixels (fx = fy)."""
    quaternion_w2c: tuple[float, float, float, float]
    """World-to-camera rotation, w first."""
    centre: tuple[float, float, float]
    """Camera centre in world coordinates."""
    radial_k: float
    """VisualSFM's radial coefficient, in 1 / pixel^2 (see the module docstring)."""


def _open_lines(path: Path):
    try:
        return path.open("r", encoding="utf-8-sig", errors="strict")
    except FileNotFoundError:
        raise SceneFormatError(path, "file missing") from None
    except OSError as exc:
        raise SceneFormatError(path, f"cannot read: {exc}") from None


def _next_content(lines, path: Path, line_no: int, expected: str) -> tuple[int, str]:
    """The next non-blank line after line `line_no`, or an error saying what was `expected`."""
    for line in lines:
        line_no += 1
        if line.strip():
            return line_no, line.strip()
    raise SceneFormatError(path, f"file ends before {expected}", line_no)


def read_nvm_cameras(path: str | Path) -> tuple[list[NvmCamera], tuple[float, float, float, float] | None]:
    """The cameras of the first model in an NVM_V3 file, and its `FixedK` (fx, cx, fy, cy) when given."""
    path = Path(path)
    with _open_lines(path) as lines:
        try:
            line_no, header = _next_content(lines, path, 0, "the NVM_V3 header")
            tokens = header.split()
            if tokens[0] != MAGIC:
                raise SceneFormatError(path, f"expected the header {MAGIC!r}, got {tokens[0][:40]!r}", line_no)
            fixed_k = None
            if len(tokens) >= 6 and tokens[1] == "FixedK":
                fixed_k = tuple(parse_number(t, path, line_no, "FixedK") for t in tokens[2:6])
            line_no, count_line = _next_content(lines, path, line_no, "the number of cameras")
            if not count_line.isdigit():
                raise SceneFormatError(path, f"expected the number of cameras, got {count_line[:40]!r}", line_no)
            cameras = []
            for _ in range(int(count_line)):
                line_no, line = _next_content(lines, path, line_no, f"camera {len(cameras) + 1} of {count_line}")
                cameras.append(_parse_camera(line, path, line_no))
        except UnicodeDecodeError as exc:
            raise SceneFormatError(path, f"not a UTF-8 text file: {exc.reason}") from None
    return cameras, fixed_k


def _parse_camera(line: str, path: Path, line_no: int) -> NvmCamera:
    fields = line.split()
    if len(fields) != CAMERA_FIELDS:
        raise SceneFormatError(
            path, f"expected {CAMERA_FIELDS} fields (name focal qw qx qy qz cx cy cz k 0), got {len(fields)}", line_no
        )
    focal, qw, qx, qy, qz, cx, cy, cz, k = (parse_number(t, path, line_no, "camera") for t in fields[1:10])
    if focal <= 0:
        raise SceneFormatError(path, f"focal length must be positive, got {focal}", line_no)
    if np.linalg.norm([qw, qx, qy, qz]) < 1e-6:
        raise SceneFormatError(path, "zero quaternion", line_no)
    return NvmCamera(fields[0].replace("\\", "/"), focal, (qw, qx, qy, qz), (cx, cy, cz), k)


def image_key(name: str) -> str:
    """A name without its suffix: Cambridge's pose files list `seq1/frame00001.png` where its model says `.jpg`."""
    return PurePosixPath(name.replace("\\", "/")).with_suffix("").as_posix()


def opencv_distortion(radial_k: float, focal_px: float, max_radius_px: float) -> Distortion | None:
    """The OpenCV (k1, k2, k3) model closest to VisualSFM's inverse radial model over radii up to `max_radius_px`.

    In normalised coordinates VisualSFM's model is r_u = r_d (1 + kappa r_d^2) with kappa = k f^2. OpenCV
    distorts undistorted points: r_d = r_u (1 + k1 r_u^2 + k2 r_u^4 + k3 r_u^6). Sampling r_d on
    [0, max_radius / f] gives pairs (r_u, r_d), and k1..k3 are the least-squares solution of
    r_d / r_u - 1 = k1 r_u^2 + k2 r_u^4 + k3 r_u^6. To first order k1 = -kappa (the series of the inverse
    is r_d = r_u (1 - kappa r_u^2 + 3 kappa^2 r_u^4 - 12 kappa^3 r_u^6 ...)).
    """
    kappa = radial_k * focal_px**2
    if kappa == 0.0:
        return None
    r_d = np.linspace(0.0, max_radius_px / focal_px, DISTORTION_SAMPLES)[1:]  # (S,)
    r_u = r_d * (1.0 + kappa * r_d**2)
    if np.any(np.diff(r_u) <= 0):
        raise ValueError(
            f"radial distortion k = {radial_k} at f = {focal_px} px folds the image within {max_radius_px:.0f} px"
        )
    basis = np.stack([r_u**2, r_u**4, r_u**6], axis=1)  # (S, 3)
    k1, k2, k3 = np.linalg.lstsq(basis, r_d / r_u - 1.0, rcond=None)[0]
    return Distortion(k1=float(k1), k2=float(k2), k3=float(k3))
