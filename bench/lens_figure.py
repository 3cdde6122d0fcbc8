"""The toy-world LENS figures (paper figure 4 style) and their numbers.

For each toy-world preset: build the density volume from the world's exact density, place
the paper's virtual cameras (outdoor: 2D plane, 5x; indoor: 3D grid, 10x) and draw the
top-down plot (dense points at camera height grey, training green, test blue, virtual red)
and a density slice.

The outdoor cameras all walk at 1.6 m, so B+ is only 2 E_max = 2 m tall and its smallest
edge makes lambda_v = 2 m / r_v: at the paper's r_v = 128 that is a 1735 x 1230 x 128 grid
(273M exact-density queries, about 6 minutes on 2 CPU cores). The figure uses r_v = 32
outdoors (6.25 cm cells, 4.3M queries); indoors it keeps r_v = 128.

Run: .venv/bin/python bench/lens_figure.py
Writes bench/results/lens_toyworld_{outdoor,indoor}.png (top-down),
bench/results/lens_toyworld_{outdoor,indoor}_slice.png and bench/results/lens_toyworld.json.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

from lens_core.datasets.toyworld import make_world
from lens_core.lens import lens_preset, plan_virtual_views, plot_density_slice, plot_top_down
from lens_core.lens.plan import unit_label

RESULTS = Path(__file__).resolve().parent / "results"
RESOLUTION = {"outdoor": 32, "indoor": 128}
"""r_v per preset (see the module docstring for why outdoor is below the paper's 128)."""


def machine() -> str:
    return f"{platform.platform()}; {os.cpu_count()} logical CPUs; numpy {np.__version__}"


def main() -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    rows = []
    for preset in ("outdoor", "indoor"):
        world = make_world(preset, seed=0)
        scene = world.scene()
        config = lens_preset(preset, resolution=RESOLUTION[preset])
        plan = plan_virtual_views(scene, world.sigma_fn, config, seed=0, progress=False)
        cameras = plan.cameras
        d_sigma = config.cameras.min_density_distance
        title = (f"LENS on the {preset} toy world: {len(cameras)} virtual cameras "
                 f"({config.cameras.views_per_image:g}x {len(plan.train_poses)} real), r_v={config.volume.resolution}")
        plot_top_down(plan.train_poses, cameras.positions, plan.volume.points, plan.test_centres,
                      height_margin=d_sigma, title=title, unit=unit_label(scene.metric_scale),
                      path=RESULTS / f"lens_toyworld_{preset}.png")
        plot_density_slice(plan.volume, plan.train_poses, cameras.positions, title=f"{preset} toy world density",
                           unit="m", path=RESULTS / f"lens_toyworld_{preset}_slice.png")
        # Ground truth check: the exact world distance from each virtual camera to matter.
        clearance = world.signed_distance(cameras.positions)
        row = {**plan.summary(), "min_clearance_m": float(clearance.min()),
               "voxel_diagonal_m": float(plan.volume.grid.spacing * np.sqrt(3))}
        rows.append(row)
        print(f"{preset}: {len(cameras)} cameras, r_i={cameras.grid_ratio:g}, volume {plan.volume.grid.shape} "
              f"({plan.volume_seconds:.1f} s), cameras {plan.camera_seconds:.3f} s, "
              f"min clearance {clearance.min():.3f} m (d_sigma {d_sigma} m)")
    report = {"machine": machine(), "command": "python " + " ".join(["bench/lens_figure.py", *sys.argv[1:]]),
              "outdoor_virtual_cameras": rows[0]["virtual_cameras"],
              "indoor_virtual_cameras": rows[1]["virtual_cameras"], "rows": rows}
    (RESULTS / "lens_toyworld.json").write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
