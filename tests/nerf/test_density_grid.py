"""One density query per checkpoint, two uses (issue #20): the grid by hand, its file, and both executors using it."""

import json

import numpy as np
import pytest
import torch

from lens_core.cameras import SceneNormalization
from lens_core.lens import lens_preset
from lens_core.lens.volume import planned_grid
from lens_core.nerf.checkpoint import load_checkpoint
from lens_core.nerf.density_grid import (
    GRID_FILE,
    GRID_METADATA,
    DensityGrid,
    DensityGridError,
    install_occupancy,
    sample_density_grid,
)
from lens_core.nerf.model import NerfW
from lens_core.nerf.view_renderer import NerfRenderer
from lens_core.stage_functions import DENSITY_GRID_FACTOR, train_nerf_stage, volume_density


def half_box(points: torch.Tensor) -> torch.Tensor:
    """Density 10 where x < 1, 0 elsewhere."""
    return torch.where(points[:, 0] < 1.0, 10.0, 0.0)


def test_sampling_a_known_density_by_hand():
    # Box [0, 2]^3 in 2^3 cells of edge 1: a jittered sample stays in its cell, so the cells with x index 0
    # (x in [0, 1)) read 10 and those with index 1 read 0.
    grid = sample_density_grid(half_box, np.array([0, 0, 0, 2, 2, 2.0]), 2, step=7, seed=3)
    assert grid.density.shape == (2, 2, 2) and (grid.step, grid.seed) == (7, 3)
    np.testing.assert_array_equal(grid.density[0], 10.0)
    np.testing.assert_array_equal(grid.density[1], 0.0)
    # Lookups: (0.5, 1.5, 0.2) is in cell (0, 1, 0): 10; (1.5, 0, 0): 0; (2.5, 0, 0) is outside the box: 0.
    np.testing.assert_array_equal(grid.density_at(np.array([[0.5, 1.5, 0.2], [1.5, 0, 0], [2.5, 0, 0]])),
                                  [10.0, 0.0, 0.0])
    # Per scene unit: NeRF = (scene - centre) x scale with scale 0.5, so scene (1, 1, 1) is NeRF (0.5, 0.5, 0.5),
    # density 10 per NeRF unit = 10 x 0.5 = 5 per scene unit.
    normalization = SceneNormalization(centre=(0.0, 0.0, 0.0), scale=0.5)
    np.testing.assert_allclose(grid.scene_sigma_fn(normalization)(np.array([[1.0, 1.0, 1.0]])), [5.0])


def test_pooling_keeps_the_largest_sample_of_each_coarse_cell():
    density = np.zeros((4, 4, 4), dtype=np.float32)
    density[3, 0, 1] = 7.0  # fine cell (3, 0, 1) lies in coarse cell (1, 0, 0): flat (1 x 2 + 0) x 2 + 0 = 4
    density[0, 0, 0] = 2.0
    grid = DensityGrid(aabb=np.array([0, 0, 0, 1, 1, 1.0]), density=density, step=0, seed=0)
    pooled = grid.pooled(2)
    assert pooled.shape == (8,) and pooled[4] == 7.0 and pooled[0] == 2.0 and np.count_nonzero(pooled) == 2
    # Mean pooling: each coarse cell holds 2^3 = 8 fine ones, so 7 / 8 = 0.875 and 2 / 8 = 0.25.
    mean = grid.pooled(2, "mean")
    assert mean[4] == 0.875 and mean[0] == 0.25 and np.count_nonzero(mean) == 2
    with pytest.raises(DensityGridError, match="pooling: must be one of max, mean, got 'median'"):
        grid.pooled(2, "median")
    with pytest.raises(DensityGridError, match="resolution 4 is not a multiple of the occupancy grid's 3"):
        grid.pooled(3)


def test_the_file_round_trips_and_damage_is_named(tmp_path):
    grid = sample_density_grid(half_box, np.array([0, 0, 0, 2, 2, 2.0]), 4, step=5, seed=1)
    grid.save(tmp_path)
    loaded = DensityGrid.load(tmp_path)
    np.testing.assert_array_equal(loaded.density, grid.density)
    np.testing.assert_array_equal(loaded.aabb, grid.aabb)
    assert (loaded.step, loaded.seed) == (5, 1)
    assert DensityGrid.load(tmp_path / "nothing-here") is None
    metadata = json.loads((tmp_path / GRID_METADATA).read_text())
    (tmp_path / GRID_METADATA).write_text(json.dumps({**metadata, "resolution": 8}))
    with pytest.raises(DensityGridError, match=r"density_grid.safetensors: density: expected shape \(8, 8, 8\)"):
        DensityGrid.load(tmp_path)
    (tmp_path / GRID_FILE).write_bytes(b"not safetensors")
    (tmp_path / GRID_METADATA).write_text(json.dumps(metadata))
    with pytest.raises(DensityGridError, match="density_grid.safetensors: density: cannot be read"):
        DensityGrid.load(tmp_path)


def test_installing_a_grid_occupies_exactly_its_dense_cells(tiny_config):
    config = tiny_config("marching")  # an 8^3 occupancy grid, threshold 0.01
    model = NerfW(config, [0, 1], aabb=(0.0, 0.0, 0.0, 2.0, 2.0, 2.0))
    grid = sample_density_grid(half_box, model.occupancy.aabb.numpy(), 16, seed=0)
    fraction = install_occupancy(model, grid)
    # Dense (10 per unit) in the half x < 1: alpha = 1 - exp(-10 x step) with step = diagonal 2 sqrt(3) / 48
    # = 0.072, alpha 0.51 > min(0.01, mean alpha 0.26): occupied; the other half alpha 0: empty. Half the cells.
    assert fraction == 0.5
    occupied = model.occupancy.occupancy.reshape(8, 8, 8)
    assert occupied[:4].all() and not occupied[4:].any()
    other = DensityGrid(aabb=np.array([0, 0, 0, 1, 1, 1.0]), density=grid.density, step=0, seed=0)
    with pytest.raises(DensityGridError, match="aabb: .* is not the model's box"):
        install_occupancy(model, other)


def test_the_nerf_stage_stores_the_grid_and_a_loader_may_install_it(tmp_path, sphere_scene, tiny_config):
    config = tiny_config("marching", iterations=4, checkpoint_every=0)
    staged = train_nerf_stage(sphere_scene, config, tmp_path / "ckpt", device="cpu")
    folder = staged.result.checkpoint
    assert (folder / GRID_FILE).is_file() and staged.density_grid_seconds > 0
    stored = DensityGrid.load(folder)
    assert stored.resolution == DENSITY_GRID_FACTOR * 8 and stored.step == 4
    trained = staged.trainer.model.eval()
    pose, camera = sphere_scene.poses[0], sphere_scene.intrinsics[0]

    def render(model, bounds):
        return NerfRenderer(model, bounds, device="cpu").render_view(pose, camera, None).rgb

    # The default: the trained occupancy, in memory (the embedded render stage) and loaded (a farm render worker).
    loaded = load_checkpoint(folder)
    assert loaded.density_grid is not None
    torch.testing.assert_close(loaded.model.occupancy.occupancy, trained.occupancy.occupancy)
    np.testing.assert_allclose(render(loaded.model, loaded.bounds), render(trained, staged.trainer.bounds), atol=1e-6)
    # occupancy="density_grid" installs the stored grid: the same cells as installing it by hand.
    installed = load_checkpoint(folder, occupancy="density_grid")
    by_hand = load_checkpoint(folder)
    install_occupancy(by_hand.model, stored)
    torch.testing.assert_close(installed.model.occupancy.occupancy, by_hand.model.occupancy.occupancy)
    with pytest.raises(ValueError, match="occupancy: must be one of trained, density_grid, got 'fresh'"):
        load_checkpoint(folder, occupancy="fresh")


def test_a_grid_from_another_step_is_ignored(tmp_path, sphere_scene, tiny_config):
    staged = train_nerf_stage(sphere_scene, tiny_config("marching", iterations=2, checkpoint_every=0),
                              tmp_path / "ckpt", device="cpu")
    folder = staged.result.checkpoint
    metadata = json.loads((folder / GRID_METADATA).read_text())
    (folder / GRID_METADATA).write_text(json.dumps({**metadata, "step": 1}))  # as if the weights moved on since
    loaded = load_checkpoint(folder, occupancy="density_grid")
    assert loaded.density_grid is None
    # The trained occupancy in the weights file stays.
    torch.testing.assert_close(loaded.model.occupancy.occupancy, staged.trainer.model.occupancy.occupancy)


def test_the_lens_volume_reads_the_grid_only_where_its_cells_are_fine_enough(tmp_path, sphere_scene, tiny_config):
    staged = train_nerf_stage(sphere_scene, tiny_config("marching", iterations=2, checkpoint_every=0),
                              tmp_path / "ckpt", device="cpu")
    model, bounds = staged.trainer.model, staged.trainer.bounds
    grid = DensityGrid.load(staged.result.checkpoint)
    cell = grid.cell_edge_scene(bounds.normalization)
    centres = sphere_scene.camera_centres[sphere_scene.indices("train")]
    # The ring of cameras is flat: B+ is 2 x E_max tall, so the volume's cells are 2 E_max / r_v. The grid's: the
    # model's box edge / 16, about 0.41 here. E_max 1, r_v 2: cells of 1.0, wider than the grid's, so a lookup loses
    # nothing; E_max 0.2, r_v 64: cells of 0.4 / 64 = 0.00625, finer, so the network is asked.
    for margin, resolution, expected in ((1.0, 2, "density_grid"), (0.2, 64, "network")):
        config = lens_preset("indoor", resolution=resolution, box_margin=margin)
        spacing = planned_grid(centres, config.volume, sphere_scene.metric_scale).spacing
        assert spacing == pytest.approx(2 * margin / resolution) and 0.3 < cell < 0.5
        sigma_fn, source = volume_density(model, bounds, grid, sphere_scene, config)
        assert source.startswith(expected)
        points = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.1]])
        if expected == "density_grid":
            np.testing.assert_allclose(sigma_fn(points), bounds.normalization.density_from_nerf(
                grid.density_at(bounds.normalization.points_to_nerf(points))))
        else:
            assert source.startswith("network (the checkpoint's density grid has cells of")
    assert volume_density(model, bounds, None, sphere_scene, lens_preset("indoor"))[1] == "network"
