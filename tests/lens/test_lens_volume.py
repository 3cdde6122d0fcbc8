"""The density volume (LENS sec. 3.2): boxes, grid, thresholds, unit conversion, chunking and the .npz file."""

import numpy as np
import pytest
from lens_analytic import AnalyticField

from lens_core.lens import DensityVolume, DensityVolumeConfig, DensityVolumeError, build_density_volume
from lens_core.lens.volume import camera_box, grow_box, volume_grid

# Two cameras: B = [(0, 0, 0), (2, 1, 1)].
CENTRES = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 1.0]])


def step_density(points: np.ndarray) -> np.ndarray:
    """30 per scene unit where x < 1, 10 elsewhere."""
    return np.where(points[:, 0] < 1.0, 30.0, 10.0)


def test_boxes_and_grid_by_hand():
    box = grow_box(camera_box(CENTRES), 0.5)
    # B+ = B grown by 0.5: [-0.5, -0.5, -0.5] .. [2.5, 1.5, 1.5], edges (3, 2, 2).
    np.testing.assert_allclose(box, [[-0.5, -0.5, -0.5], [2.5, 1.5, 1.5]])
    grid = volume_grid(box, 4)
    # lambda_v = smallest edge 2 / r_v 4 = 0.5; cells per axis 3 / 0.5 = 6 and 2 / 0.5 = 4.
    assert grid.spacing == pytest.approx(0.5)
    assert grid.shape == (6, 4, 4)
    np.testing.assert_allclose(grid.origin, [-0.5, -0.5, -0.5])
    # Cell (1, 2, 3) has its centre at origin + (ijk + 0.5) * 0.5 = (0.25, 0.75, 1.25).
    np.testing.assert_allclose(grid.cell_centres(np.array([[1, 2, 3]])), [[0.25, 0.75, 1.25]])


def test_threshold_in_scene_units_keeps_the_dense_half():
    config = DensityVolumeConfig(resolution=4, density_threshold=20.0, box_margin=0.5)
    volume = build_density_volume(step_density, CENTRES, config, metric_scale=None, progress=False)
    # Cell centres along x: -0.25, 0.25, 0.75 (x < 1: density 30 > 20) and 1.25, 1.75, 2.25 (10).
    # So 3 of 6 x-slices of 4 x 4 cells: 48 dense points, all with x < 1 and density 30.
    assert len(volume) == 48
    assert np.all(volume.points[:, 0] < 1.0)
    np.testing.assert_allclose(volume.densities, 30.0)
    np.testing.assert_allclose(volume.points, volume.grid.cell_centres(volume.voxel_indices))
    assert volume.occupancy().sum() == 48


def test_metric_units_are_converted_with_the_scene_scale():
    # 2 m per scene unit: E_max = 1 m -> 0.5 scene units (the same box as above);
    # t_sigma = 15 / m -> 30 per scene unit. On the doubled field (60 where x < 1, else 20)
    # only x < 1 passes (60 > 30, 20 < 30): 48 points. Taken as scene units (metric_scale
    # None) t_sigma stays 15 and all 96 cells pass.
    config = DensityVolumeConfig(resolution=4, density_threshold=15.0, box_margin=1.0)
    volume = build_density_volume(lambda p: 2 * step_density(p), CENTRES, config, metric_scale=2.0, progress=False)
    assert volume.margin == pytest.approx(0.5)
    assert volume.threshold == pytest.approx(30.0)
    assert volume.grid.shape == (6, 4, 4)
    assert len(volume) == 48
    unconverted = build_density_volume(lambda p: 2 * step_density(p), CENTRES,
                                       DensityVolumeConfig(resolution=4, density_threshold=15.0, box_margin=0.5),
                                       None, progress=False)
    assert unconverted.threshold == 15.0
    assert len(unconverted) == 96


def test_chunking_does_not_change_the_result():
    field = AnalyticField(np.array([[1.0, 0.5, 0.5]]), np.array([0.6]), np.zeros((0, 3)), np.zeros((0, 3)))
    calls = []

    def counting_sigma(points):
        calls.append(len(points))
        return field.sigma_fn(points)

    big = build_density_volume(field.sigma_fn, CENTRES, DensityVolumeConfig(resolution=8, box_margin=0.5), None, False)
    small = build_density_volume(counting_sigma, CENTRES,
                                 DensityVolumeConfig(resolution=8, box_margin=0.5, chunk_size=37), None, False)
    # Grid (12, 8, 8) = 768 cells in chunks of 37: 20 full chunks and one of 768 - 740 = 28.
    assert calls == [37] * 20 + [28]
    np.testing.assert_array_equal(big.voxel_indices, small.voxel_indices)
    assert len(big) > 0


def test_save_and_load_round_trip(tmp_path):
    config = DensityVolumeConfig(resolution=4, density_threshold=15.0, box_margin=1.0)
    volume = build_density_volume(lambda p: 2 * step_density(p), CENTRES, config, metric_scale=2.0, progress=False)
    path = volume.save(tmp_path / "volume.npz")
    loaded = DensityVolume.load(path)
    np.testing.assert_array_equal(loaded.points, volume.points)
    np.testing.assert_array_equal(loaded.densities, volume.densities)
    np.testing.assert_array_equal(loaded.voxel_indices, volume.voxel_indices)
    np.testing.assert_array_equal(loaded.box, volume.box)
    np.testing.assert_array_equal(loaded.camera_box, volume.camera_box)
    assert loaded.grid.shape == volume.grid.shape and loaded.grid.spacing == volume.grid.spacing
    assert (loaded.threshold, loaded.margin, loaded.metric_scale) == (30.0, 0.5, 2.0)
    assert loaded.config == config
    with np.load(path, allow_pickle=False) as data:  # plain arrays only: no pickled objects inside
        assert set(data.files) >= {"points", "densities", "grid_origin", "grid_spacing", "grid_shape", "parameters"}


def test_load_errors_name_the_file_and_field(tmp_path):
    missing = tmp_path / "missing.npz"
    np.savez(missing, points=np.zeros((0, 3)))
    with pytest.raises(DensityVolumeError, match=r"missing\.npz: missing array"):
        DensityVolume.load(missing)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not a zip")
    with pytest.raises(DensityVolumeError, match=r"garbage\.npz: not a density volume"):
        DensityVolume.load(garbage)
    volume = build_density_volume(step_density, CENTRES, DensityVolumeConfig(resolution=4, box_margin=0.5), None, False)
    good = volume.save(tmp_path / "good.npz")
    with np.load(good, allow_pickle=False) as data:
        arrays = dict(data)
    arrays["densities"] = arrays["densities"][:5]
    np.savez(tmp_path / "short.npz", **arrays)
    with pytest.raises(DensityVolumeError, match=r"short\.npz: densities: expected shape \(48,\)"):
        DensityVolume.load(tmp_path / "short.npz")


def test_bad_sigma_fn_and_bad_boxes_give_clear_errors():
    config = DensityVolumeConfig(resolution=4, box_margin=0.5)
    with pytest.raises(DensityVolumeError, match=r"sigma_fn: returned shape \(5,\) for 96 points"):
        build_density_volume(lambda p: np.zeros(5), CENTRES, config, None, False)
    with pytest.raises(DensityVolumeError, match="NaN or infinite"):
        build_density_volume(lambda p: np.full(len(p), np.nan), CENTRES, config, None, False)
    # Cameras on the plane z = 0 with no margin: B+ is flat, lambda_v would be 0.
    flat = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.0]])
    with pytest.raises(DensityVolumeError, match="zero-length edge"):
        build_density_volume(step_density, flat, DensityVolumeConfig(box_margin=0.0), None, False)
    # B+ edges (3, 2, 2) at r_v = 400: lambda_v = 0.005, 600 x 400 x 400 = 96e6 cells.
    with pytest.raises(DensityVolumeError, match=r"\(600, 400, 400\) = 96000000 cells exceeds max_grid_points"):
        build_density_volume(step_density, CENTRES, DensityVolumeConfig(resolution=400, box_margin=0.5,
                                                                          max_grid_points=10**6), None, False)
    with pytest.raises(DensityVolumeError, match="resolution"):
        DensityVolumeConfig(resolution=0)
    with pytest.raises(DensityVolumeError, match=r"camera centres: expected shape \(N, 3\)"):
        build_density_volume(step_density, np.zeros((0, 3)), config, None, False)
