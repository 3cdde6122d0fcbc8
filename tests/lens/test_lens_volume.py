"""The density volume (LENS sec. 3.2): boxes, grid, thresholds, unit conversion, chunking and the .npz file."""

import dataclasses

import numpy as np
import pytest
from lens_analytic import AnalyticField

from lens_core.cameras import SceneNormalization
from lens_core.lens import DensityVolume, DensityVolumeConfig, DensityVolumeError, build_density_volume
from lens_core.lens.virtual_cameras import candidate_grid, prune_candidates
from lens_core.lens.volume import camera_box, grow_box, occupancy_agreement, volume_grid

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


# ---- the threshold in any units (issue #14) -------------------------------------------------------


def box_density(low: float, high: float, value: float):
    """`value` per scene unit inside the cube [low, high]^3, 0 outside."""

    def sigma(points: np.ndarray) -> np.ndarray:
        inside = np.all((points >= low) & (points <= high), axis=1)
        return np.where(inside, value, 0.0)

    return sigma


def test_opacity_threshold_gives_the_same_dense_set_for_a_scene_scaled_by_10():
    # Scene A in metres (metric_scale 1): cameras at (0, 0, 0) and (2, 1, 1), E_max 0.5 m, so
    # B+ edges (3, 2, 2) and at r_v = 4 lambda_v = 0.5 m; the field is 3 / m where x < 1, 1 / m
    # elsewhere. Opacity over a voxel edge: 1 - exp(-3 x 0.5) = 0.777 and 1 - exp(-1 x 0.5) = 0.393,
    # so alpha_t = 0.5 keeps the x < 1 half: 3 of 6 x-slices of 4 x 4 cells = 48 cells.
    # Scene B is A scaled by 10 (scene units of 0.1 m, metric_scale 0.1): cameras x10, E_max = 5
    # scene units, B+ x10, lambda_v = 5 scene units (x10), the field 0.3 and 0.1 per scene unit
    # (x1/10). sigma * lambda_v = 0.3 x 5 = 1.5 and 0.1 x 5 = 0.5, the same optical depths: alpha
    # is unchanged and the same 48 cells are kept.
    config = DensityVolumeConfig(resolution=4, opacity_threshold=0.5, box_margin=0.5)

    def field_a(p):
        return np.where(p[:, 0] < 1.0, 3.0, 1.0)

    def field_b(p):
        return field_a(p / 10) / 10

    a = build_density_volume(field_a, CENTRES, config, metric_scale=1.0, progress=False)
    b = build_density_volume(field_b, CENTRES * 10, config, metric_scale=0.1, progress=False)
    assert b.grid.spacing == pytest.approx(10 * a.grid.spacing) and a.grid.spacing == pytest.approx(0.5)
    assert len(a) == len(b) == 48
    np.testing.assert_array_equal(a.voxel_indices, b.voxel_indices)
    # Thresholds: -ln(1 - 0.5) / 0.5 = 1.386 per metre; / 5 = 0.1386 per scene unit in B.
    assert a.threshold == pytest.approx(np.log(2) / 0.5) and b.threshold == pytest.approx(np.log(2) / 5)
    assert a.opacity_threshold == pytest.approx(0.5) and b.opacity_threshold == pytest.approx(0.5)
    # A density threshold of 2 per scene unit (no metric scale) instead keeps A's x < 1 half
    # (3 > 2 > 1) but nothing of B (0.3 and 0.1 < 2): a density threshold alone depends on the units.
    fixed = DensityVolumeConfig(resolution=4, density_threshold=2.0, box_margin=0.5)
    assert len(build_density_volume(field_a, CENTRES, fixed, None, False)) == 48
    assert len(build_density_volume(field_b, CENTRES * 10, dataclasses.replace(fixed, box_margin=5.0), None,
                                    False)) == 0


def test_density_threshold_is_per_nerf_unit_when_the_normalisation_is_given():
    # A NeRF that maps scene units to NeRF units with scale 0.25 (4 scene units = 1 NeRF unit): a
    # density of s per NeRF unit is 0.25 s per scene unit, so t_sigma = 20 per NeRF unit is 5 per scene
    # unit (the paper's t_sigma kept exactly for a nerf_pl model in its own units). On the step field
    # (30 where x < 1, else 10 per scene unit) 10 > 5 too: all 96 cells pass.
    normalization = SceneNormalization(centre=(1.0, 0.5, 0.5), scale=0.25)
    config = DensityVolumeConfig(resolution=4, density_threshold=20.0, box_margin=0.5)
    volume = build_density_volume(step_density, CENTRES, config, None, False, nerf_normalization=normalization)
    assert volume.threshold == pytest.approx(5.0)
    assert len(volume) == 96
    # Equivalence: as an opacity over the voxel edge in NeRF units (0.5 x 0.25 = 0.125),
    # 1 - exp(-20 x 0.125) = 0.918, the alpha the volume reports.
    assert volume.opacity_threshold == pytest.approx(1 - np.exp(-20 * 0.125))
    with pytest.raises(DensityVolumeError, match="opacity_threshold"):
        DensityVolumeConfig(opacity_threshold=1.0)


def test_pruning_removes_the_candidates_inside_a_box_of_known_size():
    # Cameras at (0, 0, 0) and (10, 10, 10), no margin: B+ = [0, 10]^3; r_v = 10 gives cells of 1 with
    # centres at k + 0.5. Matter (100 per unit) fills the cube [3, 6]^3: the cell centres 3.5, 4.5, 5.5
    # on each axis, 3 x 3 x 3 = 27 dense cells (opacity 1 - exp(-100) > 0.5).
    centres = np.array([[0.0, 0.0, 0.0], [10.0, 10.0, 10.0]])
    config = DensityVolumeConfig(resolution=10, opacity_threshold=0.5, box_margin=0.0)
    volume = build_density_volume(box_density(3.0, 6.0, 100.0), centres, config, None, False)
    assert len(volume) == 27
    np.testing.assert_allclose(np.unique(volume.points), [3.5, 4.5, 5.5])
    # Candidates at r_i = 10: spacing 1, 10 per axis at k + 0.5, 1000 in all, d_max 100 (all reachable).
    grid = candidate_grid(grow_box(camera_box(centres), 0.0), 10.0)
    assert len(grid.points) == 1000
    # d_sigma = 0.5: only the 27 candidates on a dense point (distance 0; the next is 1 away) go.
    kept = prune_candidates(grid.points, centres, volume.points, 0.5, 100.0).keep
    assert kept.sum() == 1000 - 27
    inside = np.all((grid.points > 3.0) & (grid.points < 6.0), axis=1)
    np.testing.assert_array_equal(kept, ~inside)
    # d_sigma = 1.2: also the face neighbours of the 3 x 3 x 3 block (distance 1; edge neighbours are
    # sqrt(2) = 1.41 away): 27 + 6 faces x 9 = 81 removed.
    assert prune_candidates(grid.points, centres, volume.points, 1.2, 100.0).keep.sum() == 1000 - 81


def test_occupancy_agreement_counts_by_hand():
    # The r_v = 4 grid over B+ of the two cameras above (cell centres x = -0.25 .. 2.25 in steps of 0.5,
    # 16 cells per x-slice): dense where x < 1 (slices -0.25, 0.25, 0.75: 48 cells); the "true" matter
    # is x < 0.5 (slices -0.25 and 0.25: 32 cells). True positives 32: precision 32 / 48, recall 1.
    volume = build_density_volume(step_density, CENTRES, DensityVolumeConfig(resolution=4, density_threshold=20.0,
                                                                              box_margin=0.5), None, False)
    agreement = occupancy_agreement(volume, lambda p: p[:, 0] < 0.5, chunk_size=7)
    assert (agreement.dense_cells, agreement.occupied_cells, agreement.true_positives) == (48, 32, 32)
    assert agreement.precision == pytest.approx(2 / 3) and agreement.recall == 1.0
    empty = occupancy_agreement(volume, lambda p: np.zeros(len(p), dtype=bool))
    assert empty.recall is None and empty.precision == 0.0
