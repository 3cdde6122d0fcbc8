"""Quaternions, rotation matrices and Euler angles against values computed by hand."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lens_core.cameras import (
    euler_xyz_to_matrix,
    matrix_to_euler_xyz,
    matrix_to_quaternion,
    quaternion_angle_deg,
    quaternion_to_matrix,
    rotation_angle_deg,
)
from lens_core.cameras.rotations import normalize_quaternion

S = np.sqrt(0.5)


def test_quaternion_90_deg_about_z():
    # q = (cos 45, 0, 0, sin 45) turns x onto y: R = [[0, -1, 0], [1, 0, 0], [0, 0, 1]].
    R = quaternion_to_matrix([S, 0, 0, S])
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_quaternion_180_deg_about_x():
    # q = (0, 1, 0, 0): y -> -y, z -> -z.
    np.testing.assert_allclose(quaternion_to_matrix([0, 1, 0, 0]), np.diag([1, -1, -1]), atol=1e-12)


def test_matrix_to_quaternion_is_w_first_and_canonical():
    # 90 deg about z again; w = cos 45 > 0 is kept positive.
    q = matrix_to_quaternion(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]))
    np.testing.assert_allclose(q, [S, 0, 0, S], atol=1e-12)
    # 180 deg about y: trace = -1, so the y branch of Shepperd's method is used: q = (0, 0, 1, 0).
    np.testing.assert_allclose(matrix_to_quaternion(np.diag([-1.0, 1, -1])), [0, 0, 1, 0], atol=1e-12)


def test_normalize_flips_negative_w_and_rejects_zero():
    np.testing.assert_allclose(normalize_quaternion([-2, 0, 0, 0]), [1, 0, 0, 0])
    with pytest.raises(ValueError, match="zero or non-finite"):
        normalize_quaternion([0, 0, 0, 0])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 1e-3))
def test_quaternion_matrix_round_trip(values):
    q = normalize_quaternion(values)
    R = quaternion_to_matrix(q)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    q_back = matrix_to_quaternion(R)
    # q and -q are the same rotation; both are canonical (w >= 0) unless w == 0.
    assert min(np.abs(q_back - q).max(), np.abs(q_back + q).max()) < 1e-9


def test_euler_xyz_composition_by_hand():
    # Rx(90) @ Ry(0) @ Rz(90): Rz sends x->y, then Rx sends y->z, so x maps to z.
    R = euler_xyz_to_matrix(np.radians([90, 0, 90]))
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 0, 1], atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-1.5, 1.5), st.floats(-3.0, 3.0))
def test_euler_round_trip(a, b, c):
    np.testing.assert_allclose(matrix_to_euler_xyz(euler_xyz_to_matrix([a, b, c])), [a, b, c], atol=1e-7)


def test_rotation_error_formula():
    # Identity against 30 deg about x: 2 * acos(|cos 15|) = 30 deg.
    q30 = [np.cos(np.radians(15)), np.sin(np.radians(15)), 0, 0]
    assert quaternion_angle_deg([1, 0, 0, 0], q30) == pytest.approx(30.0)
    # q and -q are the same rotation: error 0.
    assert quaternion_angle_deg(q30, -np.asarray(q30)) == pytest.approx(0.0, abs=1e-6)
    assert rotation_angle_deg(np.eye(3), np.diag([1.0, -1, -1])) == pytest.approx(180.0)
