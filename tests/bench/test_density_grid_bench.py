"""bench/density_grid.py's arithmetic, by hand."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from density_grid import jaccard, per_job  # noqa: E402


def test_jaccard_of_two_dense_sets():
    a = SimpleNamespace(voxel_indices=np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]]))
    b = SimpleNamespace(voxel_indices=np.array([[1, 0, 0], [2, 0, 0], [3, 0, 0]]))
    assert jaccard(a, b) == 2 / 4  # {1, 2} shared of {0, 1, 2, 3}
    empty = SimpleNamespace(voxel_indices=np.zeros((0, 3), dtype=int))
    assert jaccard(empty, empty) == 1.0 and jaccard(a, empty) == 0.0


def test_seconds_a_job_saves():
    # 600 views of 40 x 30 = 720,000 rays: 720 s at 1,000 rays/s, 360 s at 2,000 rays/s, so renders save 360 s;
    # the volume 100 s of network queries against 2 s of lookups saves 98 s; 458 s in all; the grid's 30 s aside.
    job = per_job(600, (40, 30), volume_s=100.0, lookup_s=2.0, trained_rays_per_s=1000.0, grid_rays_per_s=2000.0,
                  grid_s=30.0)
    assert job == {"views": 600, "size": [40, 30], "volume_seconds_saved": 98.0, "render_seconds_saved": 360.0,
                   "seconds_saved": 458.0, "grid_seconds_once_per_checkpoint": 30.0}
