"""Virtual cameras (LENS sec. 3.3): hand-worked grids and pruning, then properties on random analytic scenes."""

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import HealthCheck, given, reject, settings
from hypothesis import strategies as st
from lens_analytic import AnalyticField, empty_field, min_distances, random_poses

from lens_core.cameras import look_at, make_pose, matrix_to_euler_xyz
from lens_core.lens import (
    DensityVolumeConfig,
    VirtualCameraConfig,
    VirtualCameraError,
    build_density_volume,
    candidate_grid,
    fit_camera_plane,
    generate_virtual_cameras,
    prune_candidates,
    select_uniform,
)

PROPERTY_SETTINGS = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TOLERANCE = 1e-9


# ---- hand-worked pieces -------------------------------------------------------------------


def test_candidate_grid_3d_by_hand():
    box = np.array([[0.0, 0.0, 0.0], [4.0, 2.0, 1.0]])
    grid = candidate_grid(box, 1.0)
    # spacing = smallest edge 1 / r 1 = 1: 4 x 2 x 1 cells, centres at x 0.5..3.5, y 0.5 / 1.5, z 0.5.
    assert grid.spacing == 1.0 and len(grid.points) == 8
    np.testing.assert_allclose(np.unique(grid.points[:, 0]), [0.5, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(np.unique(grid.points[:, 1]), [0.5, 1.5])
    np.testing.assert_allclose(np.unique(grid.points[:, 2]), [0.5])
    # r = 2: spacing 0.5, 8 x 4 x 2 = 64 cells.
    assert len(candidate_grid(box, 2.0).points) == 64
    with pytest.raises(VirtualCameraError, match=r"\[8, 4, 2\] = 64 points, over max_candidates=10"):
        candidate_grid(box, 2.0, max_candidates=10)


def test_candidate_grid_on_a_horizontal_plane_by_hand():
    # Cameras at height 1 on the corners of a 4 x 2 rectangle: B = [0,4]x[0,2]x[1,1],
    # B+ with margin 0.5 = [-0.5,4.5]x[-0.5,2.5]x[0.5,1.5], smallest edge 1.
    centres = np.array([[0, 0, 1], [4, 0, 1], [0, 2, 1], [4, 2, 1.0]])
    plane = fit_camera_plane(centres, up=np.array([0, 0, 1.0]))
    np.testing.assert_allclose(plane.normal, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(plane.origin, [2, 1, 1])
    box = np.array([[-0.5, -0.5, 0.5], [4.5, 2.5, 1.5]])
    grid = candidate_grid(box, 2.0, plane)
    # spacing 1 / 2 = 0.5 over the 5 x 3 footprint: 10 x 6 = 60 points, all at the mean height 1.
    assert grid.spacing == 0.5 and len(grid.points) == 60 and grid.cells.shape == (60, 2)
    np.testing.assert_allclose(grid.points[:, 2], 1.0)
    np.testing.assert_allclose(np.unique(np.round(grid.points[:, 0], 9)), np.arange(-0.25, 4.5, 0.5))


def test_plane_fit_tilted_and_collinear():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-5, 5, size=(50, 2))
    centres = np.column_stack([xy, 0.5 * xy[:, 0]])  # the plane z = x / 2, normal (-1/2, 0, 1) / |.|
    plane = fit_camera_plane(centres, up=np.array([0, 0, 1.0]))
    np.testing.assert_allclose(plane.normal, np.array([-0.5, 0, 1]) / np.sqrt(1.25), atol=1e-9)
    np.testing.assert_allclose(plane.axes @ plane.normal, 0, atol=1e-12)
    # Cameras on a line along x: PCA alone cannot tell the plane, the up hint decides it.
    line = np.column_stack([np.linspace(0, 10, 20), np.zeros(20), np.full(20, 1.6)])
    np.testing.assert_allclose(fit_camera_plane(line, up=np.array([0, 0, 1.0])).normal, [0, 0, 1], atol=1e-9)


def test_prune_by_hand():
    train = np.zeros((1, 3))
    dense = np.array([[0.0, 0.0, 0.3]])
    points = np.array([
        [0.5, 0, 0],    # 0.5 from the camera, 0.58 from the dense point: kept
        [1.0, 0, 0],    # exactly d_max = 1: kept (only farther is dropped)
        [1.5, 0, 0],    # 1.5 > d_max: dropped
        [0, 0, 0.45],   # 0.15 from the dense point < d_sigma 0.2: dropped
        [0, 0, 0.5],    # exactly d_sigma from it: kept (only closer is dropped)
    ])
    pruned = prune_candidates(points, train, dense, min_density_distance=0.2, max_train_distance=1.0)
    assert pruned.keep.tolist() == [True, True, False, False, True]
    assert pruned.nearest_train.tolist() == [0, 0, -1, -1, 0]
    no_density = prune_candidates(points, train, None, min_density_distance=0.2, max_train_distance=1.0)
    assert no_density.keep.tolist() == [True, True, False, True, True]


def test_select_uniform_gives_each_block_its_share():
    # A 64 x 64 grid along the Z-order curve: every run of 4096 / 64 = 64 consecutive cells
    # is one aligned 8 x 8 block, so choosing 64 cells takes exactly one from each block.
    cells = np.stack(np.meshgrid(np.arange(64), np.arange(64), indexing="ij"), -1).reshape(-1, 2)
    chosen = select_uniform(cells, 64, np.random.default_rng(3))
    blocks = cells[chosen] // 8
    assert len(chosen) == 64 and len({tuple(b) for b in blocks}) == 64
    np.testing.assert_array_equal(chosen, select_uniform(cells, 64, np.random.default_rng(3)))
    assert not np.array_equal(chosen, select_uniform(cells, 64, np.random.default_rng(4)))


def test_metric_scale_converts_distances():
    # 0.5 m per scene unit: d_max = 1 m is 2 scene units, d_sigma = 0.2 m is 0.4.
    distances = VirtualCameraConfig(max_train_distance=1.0, min_density_distance=0.2, box_margin=0.1)
    scene_units = distances.scene_distances(0.5)
    assert (scene_units.max_train_distance, scene_units.min_density_distance, scene_units.margin) == (2.0, 0.4, 0.2)
    assert distances.scene_distances(None).max_train_distance == 1.0


# ---- random analytic scenes ---------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Case:
    poses: np.ndarray
    field: AnalyticField
    volume_config: DensityVolumeConfig
    camera_config: VirtualCameraConfig
    n: int
    seed: int


@st.composite
def cases(draw, dims: int | None = None) -> Case:
    """A random rig of training cameras, spheres and boxes, and LENS parameters in scene units."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    dims = draw(st.sampled_from([2, 3])) if dims is None else dims
    n_train = draw(st.integers(1, 10))
    if dims == 2:  # outdoor-like: spread in x, y, a little in height
        spread = np.array([draw(st.floats(2, 8)), draw(st.floats(2, 8)), draw(st.floats(0.0, 0.5))])
    else:
        spread = np.array([draw(st.floats(1, 4)) for _ in range(3)])
    centres = rng.uniform(0, 1, size=(n_train, 3)) * spread
    n_spheres, n_boxes = draw(st.integers(1, 3)), draw(st.integers(0, 3))
    field = AnalyticField(
        sphere_centres=rng.uniform(0, 1, size=(n_spheres, 3)) * spread,
        sphere_radii=rng.uniform(0.2, 1.2, size=n_spheres),
        box_lows=(lows := rng.uniform(-0.2, 1, size=(n_boxes, 3)) * spread),
        box_highs=lows + rng.uniform(0.1, 1.5, size=(n_boxes, 3)),
    )
    margin = draw(st.floats(0.5, 1.0))
    camera_config = VirtualCameraConfig(
        grid_dimensions=dims,
        box_margin=margin,
        min_density_distance=draw(st.floats(0.05, 0.6)),
        max_train_distance=draw(st.floats(0.8, 3.0)),
        rotation_range_deg=draw(st.floats(0.0, 60.0)),
        max_ratio=24.0,
        max_candidates=400_000,
    )
    volume_config = DensityVolumeConfig(resolution=draw(st.integers(10, 20)), density_threshold=10.0, box_margin=margin)
    return Case(random_poses(rng, centres), field, volume_config, camera_config, draw(st.integers(1, 40)),
                draw(st.integers(0, 1000)))


def generate(case: Case, volume=True):
    centres = case.poses[:, :3, 3]
    dense = build_density_volume(case.field.sigma_fn, centres, case.volume_config, None, False) if volume else None
    try:
        return dense, generate_virtual_cameras(case.poses, dense, case.camera_config, case.n, case.seed)
    except VirtualCameraError:
        reject()  # this random layout has too little free space near the cameras


@PROPERTY_SETTINGS
@given(cases())
def test_virtual_cameras_keep_every_promise(case):
    volume, cameras = generate(case)
    config, centres = case.camera_config, case.poses[:, :3, 3]
    # Exactly n, inside B+.
    assert len(cameras) == case.n and cameras.poses.shape == (case.n, 4, 4)
    assert np.all(cameras.positions >= cameras.box[0] - TOLERANCE)
    assert np.all(cameras.positions <= cameras.box[1] + TOLERANCE)
    # At least d_sigma from every dense point (brute force over all of them).
    assert np.all(min_distances(cameras.positions, volume.points) >= config.min_density_distance - TOLERANCE)
    # Within d_max of some training camera, and `nearest_train` is the nearest one.
    to_train = np.linalg.norm(cameras.positions[:, None] - centres[None], axis=-1)  # (n, N)
    assert np.all(to_train.min(axis=1) <= config.max_train_distance + TOLERANCE)
    np.testing.assert_allclose(to_train[np.arange(case.n), cameras.nearest_train], to_train.min(axis=1), atol=1e-12)
    # Each Euler angle of R_nearest^T R_virtual within theta / 2, and equal to the recorded one.
    nearest = case.poses[cameras.nearest_train, :3, :3]
    angles = matrix_to_euler_xyz(np.swapaxes(nearest, -1, -2) @ cameras.poses[:, :3, :3])
    assert np.all(np.abs(angles) <= np.radians(config.rotation_range_deg) / 2 + TOLERANCE)
    np.testing.assert_allclose(angles, cameras.perturbation_rad, atol=1e-9)
    np.testing.assert_allclose(cameras.poses[:, :3, 3], cameras.positions)
    # 2D layout: on the fitted plane.
    if config.grid_dimensions == 2:
        offsets = (cameras.positions - cameras.plane.origin) @ cameras.plane.normal
        np.testing.assert_allclose(offsets, 0.0, atol=1e-9)
    # The same seed gives the same cameras.
    again = generate_virtual_cameras(case.poses, volume, config, case.n, case.seed)
    np.testing.assert_array_equal(again.poses, cameras.poses)
    np.testing.assert_array_equal(again.nearest_train, cameras.nearest_train)


@st.composite
def enclosed_shape_cases(draw) -> Case:
    """Spheres and boxes wholly inside the camera box, each at least one voxel thick."""
    case = draw(cases(dims=3))
    centres = case.poses[:, :3, 3]
    low, high = centres.min(axis=0), centres.max(axis=0)
    voxel = (np.min(high - low) + 2 * case.volume_config.box_margin) / case.volume_config.resolution
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    radius = rng.uniform(voxel, max(voxel, np.min(high - low) / 2), size=2)
    sphere_centres = rng.uniform(low + radius[:, None], np.maximum(low + radius[:, None], high - radius[:, None]))
    half = rng.uniform(voxel, max(voxel, np.min(high - low) / 3), size=(1, 3))
    box_centre = rng.uniform(low + half, np.maximum(low + half, high - half))
    field = AnalyticField(sphere_centres, radius, box_centre - half, box_centre + half)
    return Case(case.poses, field, case.volume_config, case.camera_config, case.n, case.seed)


@PROPERTY_SETTINGS
@given(enclosed_shape_cases())
def test_virtual_cameras_clear_the_true_surface_by_d_sigma_minus_one_voxel(case):
    # Every point x of a shape at least one voxel thick has a grid cell centre inside the
    # shape within one voxel diagonal s*sqrt(3) (the ball of radius s*sqrt(3)/2 around a
    # point between x and the shape's middle holds a cell centre), and that cell is dense.
    # So d(camera, shape) >= d(camera, dense points) - s*sqrt(3) >= d_sigma - s*sqrt(3).
    volume, cameras = generate(case)
    voxel_diagonal = volume.grid.spacing * np.sqrt(3)
    clearance = case.field.distance(cameras.positions)
    assert np.all(clearance >= case.camera_config.min_density_distance - voxel_diagonal - TOLERANCE)


@PROPERTY_SETTINGS
@given(cases(), st.integers(0, 1000))
def test_a_different_seed_turns_the_cameras_differently(case, other_seed):
    if other_seed == case.seed or case.camera_config.rotation_range_deg < 1.0:
        return
    volume, cameras = generate(case)
    other = generate_virtual_cameras(case.poses, volume, case.camera_config, case.n, other_seed)
    assert not np.allclose(other.perturbation_rad, cameras.perturbation_rad)


# ---- ablation and errors ------------------------------------------------------------------


def ring_rig(count: int = 12, radius: float = 3.0) -> np.ndarray:
    """Cameras on a horizontal circle at height 1.5 looking at its centre."""
    angles = np.linspace(0, 2 * np.pi, count, endpoint=False)
    centres = np.column_stack([radius * np.cos(angles), radius * np.sin(angles), np.full(count, 1.5)])
    return np.stack([look_at(c, [0, 0, 1.5], up=[0, 0, 1]) for c in centres])


def test_skipping_the_volume_lets_cameras_into_matter():
    poses = ring_rig()
    # A sphere of radius 2.5 at the centre of the ring; cameras on the ring are 0.5 outside it.
    field = AnalyticField(np.array([[0.0, 0.0, 1.5]]), np.array([2.5]), np.zeros((0, 3)), np.zeros((0, 3)))
    volume = build_density_volume(field.sigma_fn, poses[:, :3, 3], DensityVolumeConfig(resolution=16), None, False)
    config = VirtualCameraConfig(grid_dimensions=2, max_train_distance=3.0, min_density_distance=0.3)
    with_volume = generate_virtual_cameras(poses, volume, config, n=60, seed=0)
    ablation = generate_virtual_cameras(poses, None, config, n=60, seed=0)
    switched_off = generate_virtual_cameras(poses, volume, VirtualCameraConfig(
        grid_dimensions=2, max_train_distance=3.0, min_density_distance=0.3, density_pruning=False), n=60, seed=0)
    assert with_volume.density_pruned and not ablation.density_pruned and not switched_off.density_pruned
    np.testing.assert_array_equal(ablation.positions, switched_off.positions)
    assert np.all(field.distance(with_volume.positions) > 0)
    assert np.any(field.distance(ablation.positions) == 0)  # some inside the sphere
    # The ablation needs a coarser grid for 60 cameras since nothing inside the ring is dropped.
    assert ablation.grid_ratio <= with_volume.grid_ratio


def test_unreachable_n_when_d_sigma_exceeds_the_free_space():
    # Matter everywhere except a bubble of radius 0.3 around each camera: with d_sigma = 1
    # no point can be 1 away from matter, so no candidate ever survives.
    poses = ring_rig(count=6)
    centres = poses[:, :3, 3]

    def bubbles(points):
        return np.where(min_distances(points, centres) > 0.3, 100.0, 0.0)

    volume = build_density_volume(bubbles, centres, DensityVolumeConfig(resolution=12), None, False)
    config = VirtualCameraConfig(grid_dimensions=3, min_density_distance=1.0, max_train_distance=2.0, max_ratio=8.0)
    with pytest.raises(VirtualCameraError) as error:
        generate_virtual_cameras(poses, volume, config, n=30, seed=0)
    message = str(error.value)
    for part in ("n=30", "max_ratio=8", "best was 0 candidate(s)", "d_sigma=1", "d_max=2", "3D grid",
                 "after 8 grid(s)"):
        assert part in message


def test_unreachable_n_reports_the_best_count_and_candidate_limit():
    # One camera, empty space, d_max = 0.2: a 3D grid can never put more than a few hundred
    # points in a ball of radius 0.2 before the candidate limit is hit.
    poses = make_pose(np.eye(3)[None], np.zeros((1, 3)))
    config = VirtualCameraConfig(grid_dimensions=3, box_margin=1.0, max_train_distance=0.2, max_candidates=20_000)
    with pytest.raises(VirtualCameraError, match=r"n=100000 .*over max_candidates=20000; best was \d+ candidate"):
        generate_virtual_cameras(poses, None, config, n=100_000, seed=0)
    volume = build_density_volume(empty_field().sigma_fn, poses[:, :3, 3], DensityVolumeConfig(resolution=8), None,
                                  False)
    with pytest.raises(VirtualCameraError, match="differs from the density volume"):
        generate_virtual_cameras(poses, volume, config, n=1, seed=0, metric_scale=2.0)
    with pytest.raises(VirtualCameraError, match="grid_dimensions"):
        VirtualCameraConfig(grid_dimensions=4)
