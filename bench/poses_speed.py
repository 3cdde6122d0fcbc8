"""LENS density volume and virtual-camera pruning speed (LENS sec. 3.2-3.3) on an analytic scene.

A cubic camera box B = [0, 10]^3 grown by E_max = 1 gives B+ = [-1, 11]^3, so r_v = 128
makes exactly a 128^3 = 2,097,152-cell volume. The density is analytic (spheres, boxes and
a ground slab, vectorised numpy). Candidates are a 3D grid in B+ at r_i = 48 (48^3 =
110,592) or 100 (10^6), pruned against every dense point and the training centres.
Goal: volume + pruning of > 100k candidates under 2 s on the 2-core development machine.

Run: .venv/bin/python bench/poses_speed.py
Writes bench/results/poses_speed.json (machine, command, rows, prune_seconds, ...).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import scipy
from scipy.spatial import cKDTree

from lens_core.cameras import look_at
from lens_core.lens import (
    DensityVolumeConfig,
    VirtualCameraConfig,
    build_density_volume,
    candidate_grid,
    generate_virtual_cameras,
    prune_candidates,
)

RESULTS = Path(__file__).resolve().parent / "results"
REPEATS = 3
GOAL_SECONDS = 2.0
D_SIGMA, D_MAX = 0.5, 3.0


@dataclass(frozen=True)
class Row:
    """One measured configuration (median and best of REPEATS runs)."""

    step: str
    """What was timed."""
    field: str
    """Density field."""
    grid_cells: int
    """Density volume cells."""
    dense_points: int
    """Cells denser than t_sigma."""
    candidates: int
    """Candidate camera centres pruned (0 for the volume rows)."""
    survivors: int
    """Candidates left after pruning (or cameras placed)."""
    median_seconds: float
    """Median wall time."""
    best_seconds: float
    """Fastest run."""


def machine() -> str:
    model = ""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        names = [line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                 if line.startswith("model name")]
        model = names[0] if names else ""
    return (f"{platform.platform()}; {model or platform.machine()}; {os.cpu_count()} logical CPUs; "
            f"numpy {np.__version__}; scipy {scipy.__version__}")


def training_rig(count: int = 500) -> np.ndarray:
    """Cameras at random in [0, 10]^3 plus its 8 corners (so B is that cube), looking at random targets."""
    rng = np.random.default_rng(0)
    corners = np.stack(np.meshgrid([0.0, 10.0], [0.0, 10.0], [0.0, 10.0], indexing="ij"), -1).reshape(8, 3)
    centres = np.concatenate([corners, rng.uniform(0, 10, size=(count - 8, 3))])
    targets = centres + rng.normal(size=centres.shape) * [1, 1, 0.1]
    return np.stack([look_at(c, t, up=(0, 0, 1)) for c, t in zip(centres, targets, strict=True)])


def city(points: np.ndarray) -> np.ndarray:
    """Ground slab z < 0, 6 spheres and 6 boxes: about a fifth of B+ is matter (density 100)."""
    rng = np.random.default_rng(1)
    inside = points[:, 2] < 0.0
    for centre, radius in zip(rng.uniform(0, 10, (6, 3)), rng.uniform(1.0, 2.0, 6), strict=True):
        inside |= np.sum((points - centre) ** 2, axis=1) < radius * radius
    for low, size in zip(rng.uniform(0, 9, (6, 3)), rng.uniform(1.0, 3.0, (6, 3)), strict=True):
        inside |= np.all((points >= low) & (points <= low + size), axis=1)
    return np.where(inside, 100.0, 0.0)


def half_space(points: np.ndarray) -> np.ndarray:
    """Matter below z = 5: half the volume dense (a worst case for the KD-tree)."""
    return np.where(points[:, 2] < 5.0, 100.0, 0.0)


def timed(function: Callable[[], object]) -> tuple[object, float, float]:
    times, result = [], None
    for _ in range(REPEATS):
        started = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - started)
    return result, statistics.median(times), min(times)


def main() -> None:
    poses = training_rig()
    centres = poses[:, :3, 3]
    volume_config = DensityVolumeConfig(resolution=128, density_threshold=20.0, box_margin=1.0)
    box = np.array([[-1.0] * 3, [11.0] * 3])
    rows, headline = [], {}
    for name, field in (("city", city), ("half-space", half_space), ("empty (overhead only)", np.zeros_like)):
        sigma = (lambda p: np.zeros(len(p))) if field is np.zeros_like else field
        volume, median, best = timed(lambda s=sigma: build_density_volume(s, centres, volume_config, None, False))
        rows.append(Row("density volume", name, volume.grid.size, len(volume), 0, 0, median, best))
        if field is np.zeros_like:
            continue
        for ratio in (48.0, 100.0):
            grid = candidate_grid(box, ratio)

            def prune(points=grid.points, dense=volume.points):
                # Tree builds included: this is what one grid refinement costs from scratch.
                return prune_candidates(points, cKDTree(centres), cKDTree(dense, balanced_tree=False,
                                                                          compact_nodes=False), D_SIGMA, D_MAX)

            pruned, median, best = timed(prune)
            rows.append(Row("prune (KD-trees built)", name, volume.grid.size, len(volume), len(grid.points),
                            int(pruned.keep.sum()), median, best))
            if name == "city" and ratio == 48.0:
                headline["prune_seconds"] = median
                headline["prune_candidates"] = len(grid.points)
                headline["volume_seconds"] = rows[-2].median_seconds
        config = VirtualCameraConfig(grid_dimensions=3, box_margin=1.0, min_density_distance=D_SIGMA,
                                     max_train_distance=D_MAX)
        cameras, median, best = timed(lambda v=volume, c=config: generate_virtual_cameras(poses, v, c, 5000, 0))
        rows.append(Row(f"generate n=5000 (r_i={cameras.grid_ratio:g}, {cameras.iterations} grids)", name,
                        volume.grid.size, len(volume), cameras.candidate_count, len(cameras), median, best))
    headline["volume_and_prune_seconds"] = headline["volume_seconds"] + headline["prune_seconds"]
    headline["goal_seconds"] = GOAL_SECONDS
    headline["meets_goal"] = headline["volume_and_prune_seconds"] < GOAL_SECONDS
    print(f"{'step':<44} {'field':<22} {'cells':>9} {'dense':>9} {'cands':>9} {'kept':>8} "
          f"{'median s':>9} {'best s':>8}")
    for row in rows:
        print(f"{row.step:<44} {row.field:<22} {row.grid_cells:>9} {row.dense_points:>9} {row.candidates:>9} "
              f"{row.survivors:>8} {row.median_seconds:>9.3f} {row.best_seconds:>8.3f}")
    print(json.dumps(headline, indent=2))
    RESULTS.mkdir(parents=True, exist_ok=True)
    report = {"machine": machine(), "command": "python " + " ".join(["bench/poses_speed.py", *sys.argv[1:]]),
              **headline, "rows": [asdict(row) for row in rows]}
    (RESULTS / "poses_speed.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
