"""Cooperative stopping of the long LENS loops: `should_stop()` is asked before every chunk of density queries and
every candidate grid of the virtual cameras, and the first True ends the loop with Stopped, naming where."""

import numpy as np
import pytest
from lens_analytic import min_distances

from lens_core.cameras import look_at
from lens_core.lens import DensityVolumeConfig, VirtualCameraConfig, build_density_volume, generate_virtual_cameras
from lens_core.stopping import Stopped

# Two cameras: B = [(0, 0, 0), (2, 1, 1)]; grown by 0.5 and cut at r_v = 8 along its smallest edge (2), the grid is
# (12, 8, 8) = 768 cells: 21 chunks of 37 (20 full, one of 28).
CENTRES = np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 1.0]])


def stop_on_call(number: int):
    """A should_stop that answers True on its `number`-th call; `.calls` counts them."""

    def should_stop() -> bool:
        should_stop.calls += 1
        return should_stop.calls >= number

    should_stop.calls = 0
    return should_stop


def test_the_density_volume_stops_between_chunks():
    queried = []

    def sigma(points):
        queried.append(len(points))
        return np.full(len(points), 30.0)

    config = DensityVolumeConfig(resolution=8, box_margin=0.5, chunk_size=37)
    should_stop = stop_on_call(3)
    with pytest.raises(Stopped, match=r"the density volume \(chunk 3 of 21\)"):
        build_density_volume(sigma, CENTRES, config, None, False, should_stop=should_stop)
    assert queried == [37, 37]  # chunks 1 and 2 ran; asked before chunk 3, the loop ended
    assert should_stop.calls == 3
    whole = build_density_volume(sigma, CENTRES, config, None, False, should_stop=lambda: False)
    assert len(whole) == 768  # never asked to stop: every cell is dense (30 > 20 per unit)


def test_camera_placement_stops_between_grids():
    # Matter everywhere but a bubble of radius 0.3 around each of 6 cameras on a ring: with d_sigma = 1 no candidate
    # survives, so placement would refine the grid 8 times (r_0 = 1 up to max_ratio = 8) and then give up.
    angles = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    centres = np.stack([3 * np.cos(angles), 3 * np.sin(angles), np.full(6, 1.5)], axis=-1)
    poses = np.stack([look_at(c, [0, 0, 1.5], up=[0, 0, 1]) for c in centres])

    def bubbles(points):
        return np.where(min_distances(points, centres) > 0.3, 100.0, 0.0)

    volume = build_density_volume(bubbles, centres, DensityVolumeConfig(resolution=12), None, False)
    config = VirtualCameraConfig(grid_dimensions=3, min_density_distance=1.0, max_train_distance=2.0, max_ratio=8.0)
    should_stop = stop_on_call(4)
    with pytest.raises(Stopped, match=r"the virtual camera placement \(grid 4\)"):
        generate_virtual_cameras(poses, volume, config, n=30, seed=0, should_stop=should_stop)
    assert should_stop.calls == 4  # grids 1 to 3 were tried, the 4th never built
