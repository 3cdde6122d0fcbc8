"""Camera-to-world poses, axis conventions and perturbation, against hand-computed values."""

import numpy as np
import pytest

from lens_core.cameras import (
    check_poses,
    invert_pose,
    look_at,
    make_pose,
    matrix_to_euler_xyz,
    opencv_to_opengl,
    opengl_to_opencv,
    perturb_poses,
    perturb_rotations,
)


def test_invert_pose_by_hand():
    # 90 deg about z, centre (1, 2, 3): w2c = [R^T, -R^T t], R^T t = (2, -1, 3).
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    inv = invert_pose(make_pose(R, [1, 2, 3]))
    np.testing.assert_allclose(inv[:3, :3], R.T)
    np.testing.assert_allclose(inv[:3, 3], [-2, 1, -3])
    np.testing.assert_allclose(inv @ make_pose(R, [1, 2, 3]), np.eye(4), atol=1e-12)


def test_opengl_opencv_axes():
    # An OpenGL camera at the origin looking down world -z (identity c2w) is, in OpenCV
    # axes, a camera whose z (forward) axis is world -z and whose y (down) axis is world -y.
    cv = opengl_to_opencv(np.eye(4))
    np.testing.assert_allclose(cv[:3, 2], [0, 0, -1])
    np.testing.assert_allclose(cv[:3, 1], [0, -1, 0])
    np.testing.assert_allclose(cv[:3, 0], [1, 0, 0])
    pose = make_pose(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]), [4, 5, 6])
    np.testing.assert_allclose(opencv_to_opengl(opengl_to_opencv(pose)), pose)
    # The camera centre never changes with the axis convention.
    np.testing.assert_allclose(opengl_to_opencv(pose)[:3, 3], [4, 5, 6])


def test_look_at_points_z_at_target():
    # Eye at the origin looking along +x with z up: forward = x, right = forward x up = -y,
    # down = forward x right = -z.
    pose = look_at([0, 0, 0], [5, 0, 0], up=[0, 0, 1])
    np.testing.assert_allclose(pose[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 1], [0, 0, -1], atol=1e-12)
    with pytest.raises(ValueError, match="parallel"):
        look_at([0, 0, 0], [0, 0, 3], up=[0, 0, 1])


def test_perturb_rotations_stays_within_half_angle_in_camera_frame():
    rng = np.random.default_rng(0)
    base = np.stack([look_at([i, 0, 0], [i, 5, 1]) for i in range(50)])
    out, angles = perturb_rotations(base, np.radians(20), rng)
    rel = np.swapaxes(base[:, :3, :3], -1, -2) @ out[:, :3, :3]
    recovered = matrix_to_euler_xyz(rel)
    np.testing.assert_allclose(recovered, angles, atol=1e-9)
    assert np.all(np.abs(recovered) <= np.radians(10) + 1e-12)
    np.testing.assert_allclose(out[:, :3, 3], base[:, :3, 3])


def test_perturb_poses_moves_centres_by_at_most_t():
    rng = np.random.default_rng(1)
    base = np.repeat(np.eye(4)[None], 20, axis=0)
    out = perturb_poses(base, np.radians(5), 0.1, rng)
    assert np.all(np.abs(out[:, :3, 3]) <= 0.1)
    assert np.abs(out[:, :3, 3]).max() > 0.05
    check_poses(out)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda p: p.__setitem__((2, 0, 3), np.nan), r"poses\[2\]: pose has NaN"),
        (lambda p: p.__setitem__((1, 3, 0), 1.0), r"poses\[1\]: last row"),
        (lambda p: p.__setitem__((0, 0, 0), 2.0), r"poses\[0\]: rotation part"),
    ],
)
def test_check_poses_names_index_and_problem(mutate, message):
    poses = np.repeat(np.eye(4)[None], 3, axis=0)
    mutate(poses)
    with pytest.raises(ValueError, match=message):
        check_poses(poses)
    with pytest.raises(ValueError, match=r"expected shape \(N, 4, 4\)"):
        check_poses(np.eye(4))
