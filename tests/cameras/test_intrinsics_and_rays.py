"""Pinhole intrinsics, OpenCV distortion and camera rays against hand-computed values."""

import numpy as np
import pytest

from lens_core.cameras import Distortion, Intrinsics, camera_rays, look_at, make_pose


def test_project_by_hand():
    # fx = 100, cx = 50: the point (1, 0.5, 2) -> x/z = 0.5, y/z = 0.25 -> (100*0.5+50, 80*0.25+40).
    cam = Intrinsics(100, 80, fx=100, fy=80, cx=50, cy=40)
    np.testing.assert_allclose(cam.project([1.0, 0.5, 2.0]), [100.0, 60.0])
    np.testing.assert_allclose(cam.K, [[100, 0, 50], [0, 80, 40], [0, 0, 1]])


def test_from_fov_and_resize():
    # 90 deg horizontal fov at width 200: f = 100 / tan(45) = 100.
    cam = Intrinsics.from_fov(200, 100, 90.0)
    assert cam.fx == pytest.approx(100.0) and cam.cx == 100.0 and cam.cy == 50.0
    half = cam.resized(100, 50)
    assert (half.fx, half.fy, half.cx, half.cy) == pytest.approx((50, 50, 50, 25))


def test_distortion_by_hand_and_undistort_inverts_it():
    # k1 = 0.1 only: (0.5, 0) has r^2 = 0.25, radial = 1.025, so it distorts to (0.5125, 0).
    d = Distortion(k1=0.1)
    np.testing.assert_allclose(d.distort([0.5, 0.0]), [0.5125, 0.0])
    # Tangential p1 = 0.01 at (0.2, 0.1): dx = 2 p1 x y = 0.0004, dy = p1 (r^2 + 2 y^2) = 0.0007.
    np.testing.assert_allclose(Distortion(p1=0.01).distort([0.2, 0.1]), [0.2004, 0.1007])
    full = Distortion(k1=-0.2, k2=0.05, p1=0.001, p2=-0.002, k3=0.01)
    xy = np.random.default_rng(0).uniform(-0.6, 0.6, size=(100, 2))
    np.testing.assert_allclose(full.undistort(full.distort(xy)), xy, atol=1e-8)


def test_unproject_undoes_project_with_distortion():
    cam = Intrinsics(640, 480, 500, 500, 320, 240, Distortion(k1=-0.1, p2=0.001))
    pts = np.array([[0.3, -0.2, 2.0], [-1.0, 0.5, 4.0]])
    dirs = cam.unproject(cam.project(pts))
    np.testing.assert_allclose(dirs, pts / pts[:, 2:3], atol=1e-8)


def test_zero_distortion_is_dropped_and_bad_values_named():
    assert Intrinsics(4, 3, 1, 1, 2, 1.5, Distortion()).distortion is None
    with pytest.raises(ValueError, match="intrinsics.width"):
        Intrinsics(0, 3, 1, 1, 0, 0)
    with pytest.raises(ValueError, match="intrinsics.fx"):
        Intrinsics(4, 3, float("nan"), 1, 0, 0)
    cam = Intrinsics(4, 3, 1, 1, 2, 1.5, Distortion(k1=0.2))
    assert Intrinsics.from_dict(cam.to_dict()) == cam


def test_camera_rays_by_hand():
    # A 2x2 image with f = 1, c = (1, 1): pixel centres at (0.5, 0.5) .. (1.5, 1.5),
    # so camera-frame directions are (+-0.5, +-0.5, 1) / sqrt(1.5).
    cam = Intrinsics(2, 2, 1.0, 1.0, 1.0, 1.0)
    rays = camera_rays(np.eye(4), cam)
    assert len(rays) == 4
    expected = np.array([[-0.5, -0.5, 1], [0.5, -0.5, 1], [-0.5, 0.5, 1], [0.5, 0.5, 1]]) / np.sqrt(1.5)
    np.testing.assert_allclose(rays.directions, expected)
    np.testing.assert_allclose(rays.depth_scale, 1 / np.sqrt(1.5))
    np.testing.assert_allclose(rays.origins, 0.0)


def test_camera_rays_follow_the_pose():
    # The centre pixel of a camera at (1, 2, 3) looking along +x points along +x.
    cam = Intrinsics(3, 3, 2.0, 2.0, 1.5, 1.5)
    pose = look_at([1, 2, 3], [10, 2, 3])
    rays = camera_rays(pose, cam, pixels=np.array([[1.5, 1.5]]))
    np.testing.assert_allclose(rays.directions[0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rays.origins[0], [1, 2, 3])
    # A translated identity pose moves only the origins.
    shifted = camera_rays(make_pose(np.eye(3), [0, 0, 5]), cam)
    np.testing.assert_allclose(shifted.origins[:, 2], 5.0)
