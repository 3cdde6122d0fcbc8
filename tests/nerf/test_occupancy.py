"""The occupancy grid: built from density queries, skips empty space, and renders agree with and without it."""

import dataclasses

import torch

from lens_core.cameras import Intrinsics
from lens_core.nerf.occupancy import OccupancyGrid
from lens_core.nerf.train import Trainer
from lens_core.nerf.view_renderer import NerfRenderer

BOX = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)


def ball_density(points: torch.Tensor) -> torch.Tensor:
    """Density 100 inside the ball of radius 0.5 at the origin, 0 outside."""
    return torch.where(points.norm(dim=-1) < 0.5, 100.0, 0.0)


def test_grid_update_marks_the_ball():
    # 16^3 cells of edge 0.125 over [-1, 1]^3; half diagonal of a cell = 0.125 * sqrt(3) / 2 = 0.108.
    # Opacity inside over a step of 0.01: 1 - exp(-1) = 0.63 > 0.01; outside 0. A cell whose centre lies
    # within 0.5 - 0.108 of the origin is entirely inside (occupied), beyond 0.5 + 0.108 entirely outside.
    grid = OccupancyGrid(BOX, 16)
    grid.update(ball_density, step_size=0.01, threshold=0.01, generator=torch.Generator().manual_seed(0))
    radius = grid.cell_centres(torch.arange(16**3)).norm(dim=-1)
    assert bool(grid.occupancy[radius < 0.5 - 0.109].all())
    assert not bool(grid.occupancy[radius > 0.5 + 0.109].any())
    # The ball fills 4/3 pi 0.125 / 8 = 6.5% of the box.
    assert 0.03 < grid.occupied_fraction < 0.12


def test_marching_skips_empty_space():
    grid = OccupancyGrid(BOX, 16)
    grid.update(ball_density, step_size=0.01, threshold=0.01, generator=torch.Generator().manual_seed(0))
    origins = torch.tensor([[-2.0, 0.0, 0.0], [-2.0, 0.9, 0.0]])  # through the centre; past the ball
    directions = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    near, far = torch.zeros(2), torch.full((2,), 4.0)
    kept = grid.sampling(origins, directions, near, far, step_size=0.01)
    every = grid.sampling(origins, directions, near, far, step_size=0.01, skip_empty=False)
    # Without skipping both rays march the box, t in [1, 3]: 200 steps of 0.01 each.
    assert every.mask.sum(dim=-1).tolist() == [200, 200]
    # With skipping: the centre ray keeps about the ball's chord (t in [1.5, 2.5], 100 steps, plus at most
    # one boundary cell of 0.125 = 12.5 steps at each end); the other ray misses the ball entirely.
    centre_t = kept.t[0][kept.mask[0]]
    assert 100 <= int(kept.mask[0].sum()) <= 125
    assert float(centre_t.min()) > 1.5 - 0.126 and float(centre_t.max()) < 2.5 + 0.126
    assert int(kept.mask[1].sum()) == 0


def test_grid_renders_agree_with_plain_marching(sphere_scene, tiny_config):
    config = tiny_config("marching", iterations=400, checkpoint_every=0, lr=1e-2, lr_final=1e-2)
    config = config.replace(occupancy=dataclasses.replace(config.occupancy, resolution=16))
    trainer = Trainer(sphere_scene, config, device="cpu", progress=False)
    trainer.fit()
    trainer.model.update_occupancy(trainer.generator)
    grid = trainer.model.occupancy
    assert grid.occupied_fraction < 0.3  # the sphere and its surroundings only

    renderer = NerfRenderer(trainer.model, trainer.bounds, device="cpu")
    rays = renderer.view_rays(sphere_scene.poses[5], Intrinsics.from_fov(8, 8, 50.0), 14)
    skipping = renderer.render_rays(rays)
    occupied = grid.occupancy.clone()
    grid.occupancy.fill_(True)  # the same marching and early termination, no empty-space skipping
    plain = renderer.render_rays(rays)
    grid.occupancy.copy_(occupied)
    assert skipping.samples_evaluated < 0.6 * plain.samples_evaluated
    assert float((skipping.rgb - plain.rgb).abs().mean()) < 0.01
    assert float((skipping.rgb - plain.rgb).abs().max()) < 0.1
    assert float((skipping.accumulation - plain.accumulation).abs().max()) < 0.1
