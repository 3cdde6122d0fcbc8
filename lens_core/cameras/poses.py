"""4x4 camera-to-world poses in OpenCV camera axes (x right, y down, z forward).

Readers convert poses to this convention at the edge and writers convert back
(DESIGN.md). OpenGL / nerfstudio / Blender cameras have x right, y up and look down -z.
"""

from __future__ import annotations

import numpy as np

from lens_core.cameras.rotations import euler_xyz_to_matrix, is_rotation

# Flipping the camera's y and z axes maps OpenGL camera axes to OpenCV and back.
_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])


def make_pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation and (..., 3) translation to (..., 4, 4) homogeneous matrices."""
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    pose = np.zeros(rotation.shape[:-2] + (4, 4))
    pose[..., :3, :3] = rotation
    pose[..., :3, 3] = translation
    pose[..., 3, 3] = 1.0
    return pose


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (..., 4, 4) transform: [R t]^-1 = [R^T, -R^T t]."""
    pose = np.asarray(pose, dtype=np.float64)
    rot_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    return make_pose(rot_t, -(rot_t @ pose[..., :3, 3:4])[..., 0])


def opengl_to_opencv(c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world in OpenGL camera axes -> OpenCV camera axes, (..., 4, 4)."""
    return np.asarray(c2w, dtype=np.float64) @ _FLIP_YZ


def opencv_to_opengl(c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world in OpenCV camera axes -> OpenGL / nerfstudio camera axes, (..., 4, 4)."""
    return np.asarray(c2w, dtype=np.float64) @ _FLIP_YZ


def camera_centres(c2w: np.ndarray) -> np.ndarray:
    """(N, 4, 4) camera-to-world -> (N, 3) camera centres in world coordinates."""
    return np.asarray(c2w, dtype=np.float64)[..., :3, 3]


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera-to-world for a camera at `eye` looking at `target`.

    The camera's z axis points at the target and its y axis (image down) points away
    from `up` as far as it can.
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to `up`")
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    return make_pose(np.stack([right, down, forward], axis=-1), eye)


def perturb_rotations(c2w: np.ndarray, max_angle_rad: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Turn each camera about its own x, y and z axes by angles drawn from U[-a/2, a/2].

    LENS section 3.3: a virtual camera copies its nearest training camera's orientation,
    then each axis is perturbed in the camera frame. Returns the new (N, 4, 4) poses and
    the (N, 3) angles used; the centres are unchanged.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    angles = rng.uniform(-max_angle_rad / 2, max_angle_rad / 2, size=c2w.shape[:-2] + (3,))
    out = c2w.copy()
    out[..., :3, :3] = c2w[..., :3, :3] @ euler_xyz_to_matrix(angles)
    return out, angles


def perturb_poses(
    c2w: np.ndarray, rotation_rad: float, translation: float, rng: np.random.Generator
) -> np.ndarray:
    """Rotation perturbation as `perturb_rotations`, plus a centre shift drawn from U[-t, t]^3."""
    out, _ = perturb_rotations(c2w, rotation_rad, rng)
    out[..., :3, 3] += rng.uniform(-translation, translation, size=out.shape[:-2] + (3,))
    return out


def check_poses(c2w: np.ndarray, what: str = "poses") -> np.ndarray:
    """Validate an (N, 4, 4) stack of rigid camera-to-world transforms; returns float64.

    Raises ValueError naming `what`, the first bad index and the problem.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4):
        raise ValueError(f"{what}: expected shape (N, 4, 4), got {c2w.shape}")
    finite = np.all(np.isfinite(c2w), axis=(1, 2))
    if not np.all(finite):
        raise ValueError(f"{what}[{int(np.argmin(finite))}]: pose has NaN or infinite entries")
    bottom = np.all(np.abs(c2w[:, 3] - [0, 0, 0, 1]) < 1e-6, axis=1)
    if not np.all(bottom):
        raise ValueError(f"{what}[{int(np.argmin(bottom))}]: last row must be [0, 0, 0, 1]")
    rigid = is_rotation(c2w[:, :3, :3], atol=1e-3)
    if not np.all(rigid):
        raise ValueError(f"{what}[{int(np.argmin(rigid))}]: rotation part is not orthonormal with det +1")
    return c2w
