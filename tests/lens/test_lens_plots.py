"""The figure-4-style top-down plot and the density slice: real PNGs with the right colours in them."""

import io

import numpy as np
from lens_analytic import AnalyticField
from PIL import Image

from lens_core.cameras import look_at
from lens_core.lens import DensityVolumeConfig, VirtualCameraConfig, build_density_volume, generate_virtual_cameras
from lens_core.lens.plots import (
    BLUE,
    GREEN,
    RED,
    densest_slice,
    plot_density_slice,
    plot_top_down,
    points_at_camera_height,
    top_down_frame,
)


def ring_poses(count: int = 16, radius: float = 3.0, height: float = 1.5) -> np.ndarray:
    angles = np.linspace(0, 2 * np.pi, count, endpoint=False)
    centres = np.column_stack([radius * np.cos(angles), radius * np.sin(angles), np.full(count, height)])
    return np.stack([look_at(c, [0, 0, height], up=[0, 0, 1]) for c in centres])


def pixels_near(png: bytes, colour: str, tolerance: int = 40) -> int:
    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int64)
    target = np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)])
    return int(np.sum(np.all(np.abs(image - target) <= tolerance, axis=-1)))


def test_top_down_frame_of_z_up_cameras_keeps_world_axes():
    # look_at with up = +z gives cameras whose image-down axis is -z on average: up = +z,
    # screen x = world x, screen y = up x x = world y.
    frame = top_down_frame(ring_poses())
    np.testing.assert_allclose(frame.up, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(frame.x_axis, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(frame.y_axis, [0, 1, 0], atol=1e-12)
    assert frame.labels == ("x", "y")


def test_only_dense_points_at_camera_height_are_drawn():
    frame = top_down_frame(ring_poses())
    points = np.array([[0, 0, 0.0], [0, 0, 1.2], [0, 0, 1.5], [0, 0, 2.1], [0, 0, 2.2]])
    # Cameras at heights 1.5 to 2.0, margin 0.2: the band is [1.3, 2.2].
    kept = points_at_camera_height(frame, points, np.array([1.5, 2.0]), 0.2)
    np.testing.assert_allclose(kept[:, 2], [1.5, 2.1, 2.2])


def test_plots_are_pngs_with_every_camera_colour(tmp_path):
    poses = ring_poses()
    field = AnalyticField(np.array([[0.0, 0.0, 1.5]]), np.array([1.5]), np.zeros((0, 3)), np.zeros((0, 3)))
    volume = build_density_volume(field.sigma_fn, poses[:, :3, 3], DensityVolumeConfig(resolution=16), None, False)
    cameras = generate_virtual_cameras(poses, volume, VirtualCameraConfig(max_train_distance=2.0), n=80, seed=0)
    test_centres = ring_poses(8, radius=2.0)[:, :3, 3]
    png = plot_top_down(poses, cameras.positions, volume.points, test_centres, path=tmp_path / "top.png")
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and (tmp_path / "top.png").read_bytes() == png
    assert Image.open(io.BytesIO(png)).size == (880, 770)  # 8 x 7 inches at 110 dpi
    for colour in (RED, GREEN, BLUE):
        assert pixels_near(png, colour) > 50, colour
    without_test = plot_top_down(poses, cameras.positions, volume.points)
    assert pixels_near(without_test, BLUE) == 0
    slice_png = plot_density_slice(volume, poses, cameras.positions, path=tmp_path / "slice.png")
    assert pixels_near(slice_png, "#000000", tolerance=10) > 1000  # the sphere's cross-section in black
    assert pixels_near(slice_png, RED) > 50 and pixels_near(slice_png, GREEN) > 50


def test_densest_slice_within_the_camera_heights():
    poses = ring_poses(height=1.5)
    # A slab of matter 1.0 <= z <= 1.3 below the cameras (at 1.5) and a ball at camera height.
    field = AnalyticField(np.array([[0.0, 0.0, 1.5]]), np.array([0.5]), np.array([[-4, -4, 1.0]]),
                          np.array([[4, 4, 1.3]]))
    volume = build_density_volume(field.sigma_fn, poses[:, :3, 3], DensityVolumeConfig(resolution=10), None, False)
    # All cameras share z = 1.5, so the only candidate slice is the one holding z = 1.5,
    # although the slab's slices hold far more dense cells.
    index = densest_slice(volume, 2, poses[:, 2, 3])
    bottom = volume.grid.origin[2] + index * volume.grid.spacing
    assert bottom <= 1.5 < bottom + volume.grid.spacing
    # With cameras spanning 1.0 to 1.5 the slab's slices win.
    index = densest_slice(volume, 2, np.array([1.0, 1.5]))
    assert 1.0 <= volume.grid.origin[2] + (index + 0.5) * volume.grid.spacing <= 1.3


def test_heading_arrows_follow_the_optical_axis():
    from lens_core.lens.plots import TopDownFrame, heading_arrows

    frame = TopDownFrame(x_axis=np.array([1.0, 0, 0]), y_axis=np.array([0, 1.0, 0]), up=np.array([0, 0, 1.0]),
                         labels=("x", "y"))
    looking_along_y = np.eye(4)
    # OpenCV camera axes as columns: x right = world x, y down = world -z, z forward = world +y.
    looking_along_y[:3, :3] = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    looking_along_y[:3, 3] = [1.0, 2.0, 3.0]
    looking_down = np.eye(4)
    looking_down[:3, :3] = np.diag([1.0, -1.0, -1.0])  # forward = world -z: nothing to draw from above
    tails, vectors = heading_arrows(frame, np.stack([looking_along_y, looking_down]), length=0.5)
    np.testing.assert_allclose(tails, [[1.0, 2.0], [0.0, 0.0]])
    np.testing.assert_allclose(vectors, [[0.0, 0.5], [0.0, 0.0]], atol=1e-12)


def test_virtual_and_test_headings_are_drawn_when_their_poses_are_given():
    poses = ring_poses(12, radius=1.0)
    field = AnalyticField(np.array([[0.0, 0.0, 1.5]]), np.array([1.5]), np.zeros((0, 3)), np.zeros((0, 3)))
    volume = build_density_volume(field.sigma_fn, poses[:, :3, 3], DensityVolumeConfig(resolution=16), None, False)
    cameras = generate_virtual_cameras(poses, volume, VirtualCameraConfig(max_train_distance=2.0), n=80, seed=0)
    test_poses = ring_poses(8, radius=2.0)
    plain = plot_top_down(poses, cameras.positions, None, test_poses[:, :3, 3])
    with_headings = plot_top_down(poses, cameras.positions, None, test_poses[:, :3, 3],
                                  virtual_poses=cameras.poses, test_poses=test_poses)
    # 80 red and 8 blue arrows add ink of those colours; the dots alone stay as they were.
    assert pixels_near(with_headings, RED) > pixels_near(plain, RED) + 80
    assert pixels_near(with_headings, BLUE) > pixels_near(plain, BLUE) + 8
