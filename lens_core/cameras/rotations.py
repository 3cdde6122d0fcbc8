"""Rotations: quaternions (w first), rotation matrices and XYZ Euler angles.

All functions accept a leading batch shape: a quaternion is (..., 4), a matrix (..., 3, 3).
"""

from __future__ import annotations

import numpy as np


def normalize_quaternion(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with a non-negative w, the canonical one of the pair {q, -q}."""
    q = np.asarray(q, dtype=np.float64)  # (..., 4)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12) or not np.all(np.isfinite(norm)):
        raise ValueError("quaternion has zero or non-finite norm")
    q = q / norm
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternion (w, x, y, z) to (..., 3, 3) rotation matrix (Hamilton convention)."""
    w, x, y, z = np.moveaxis(normalize_quaternion(q), -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrix to (..., 4) unit quaternion (w, x, y, z) with w >= 0.

    Shepperd's method: take the largest of the four squared components to stay
    numerically stable near 180 degree rotations.
    """
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    trace = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    # 4 * squared magnitude of (w, x, y, z), each up to a common factor.
    candidates = np.stack(
        [1 + trace, 1 + 2 * m[:, 0, 0] - trace, 1 + 2 * m[:, 1, 1] - trace, 1 + 2 * m[:, 2, 2] - trace],
        axis=-1,
    )  # (B, 4)
    best = np.argmax(candidates, axis=-1)
    q = np.empty((m.shape[0], 4))
    for k in range(4):
        sel = best == k
        if not np.any(sel):
            continue
        s = np.sqrt(np.maximum(candidates[sel, k], 1e-300)) * 2  # = 4 * |component k|
        r = m[sel]
        # Off-diagonal sums and differences, each 4 * (product of two components).
        w_x, w_y, w_z = r[:, 2, 1] - r[:, 1, 2], r[:, 0, 2] - r[:, 2, 0], r[:, 1, 0] - r[:, 0, 1]
        x_y, x_z, y_z = r[:, 0, 1] + r[:, 1, 0], r[:, 0, 2] + r[:, 2, 0], r[:, 1, 2] + r[:, 2, 1]
        if k == 0:
            q[sel] = np.stack([s / 4, w_x / s, w_y / s, w_z / s], -1)
        elif k == 1:
            q[sel] = np.stack([w_x / s, s / 4, x_y / s, x_z / s], -1)
        elif k == 2:
            q[sel] = np.stack([w_y / s, x_y / s, s / 4, y_z / s], -1)
        else:
            q[sel] = np.stack([w_z / s, x_z / s, y_z / s, s / 4], -1)
    return normalize_quaternion(q).reshape(R.shape[:-2] + (4,))


def axis_rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation by `angle` radians about coordinate axis 0 (x), 1 (y) or 2 (z)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(angle), np.zeros_like(angle)
    if axis == 0:
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == 1:
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    elif axis == 2:
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    else:
        raise ValueError(f"axis must be 0, 1 or 2, got {axis}")
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def euler_xyz_to_matrix(angles: np.ndarray) -> np.ndarray:
    """(..., 3) angles (a, b, c) in radians to R = Rx(a) @ Ry(b) @ Rz(c).

    Applied to a camera's rotation as R_c2w @ R, this turns the camera about its own x,
    then y, then z axis (intrinsic rotations in the camera frame).
    """
    angles = np.asarray(angles, dtype=np.float64)
    return axis_rotation(0, angles[..., 0]) @ axis_rotation(1, angles[..., 1]) @ axis_rotation(2, angles[..., 2])


def matrix_to_euler_xyz(R: np.ndarray) -> np.ndarray:
    """Inverse of `euler_xyz_to_matrix` for |b| < 90 degrees: (..., 3, 3) -> (..., 3) radians.

    With R = Rx(a) Ry(b) Rz(c): R[0, 2] = sin b, R[1, 2] = -sin a cos b, R[2, 2] = cos a cos b,
    R[0, 1] = -cos b sin c, R[0, 0] = cos b cos c.
    """
    R = np.asarray(R, dtype=np.float64)
    b = np.arcsin(np.clip(R[..., 0, 2], -1.0, 1.0))
    a = np.arctan2(-R[..., 1, 2], R[..., 2, 2])
    c = np.arctan2(-R[..., 0, 1], R[..., 0, 0])
    return np.stack([a, b, c], axis=-1)


def quaternion_angle_deg(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Rotation error 2 * acos(|<q1, q2>|) in degrees (DESIGN.md), for (..., 4) inputs."""
    dot = np.abs(np.sum(normalize_quaternion(q1) * normalize_quaternion(q2), axis=-1))
    return np.degrees(2.0 * np.arccos(np.clip(dot, 0.0, 1.0)))


def rotation_angle_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Angle of the relative rotation between (..., 3, 3) matrices, in degrees."""
    return quaternion_angle_deg(matrix_to_quaternion(R1), matrix_to_quaternion(R2))


def is_rotation(R: np.ndarray, atol: float = 1e-4) -> np.ndarray:
    """(...,) bool: orthonormal with determinant +1, within `atol`."""
    R = np.asarray(R, dtype=np.float64)
    eye = np.eye(3)
    ortho = np.all(np.abs(np.swapaxes(R, -1, -2) @ R - eye) < atol, axis=(-1, -2))
    return ortho & (np.abs(np.linalg.det(R) - 1.0) < atol)
