"""Why the NeRF density volume keeps no cells: the NeRF-W's density at the toy world's surfaces (issue #14).

`bench/accuracy.py` builds the density volume of each toy seed from its NeRF-W (fast preset, 600 steps) with
the presets' opacity threshold alpha_t = 0.14 over a voxel edge, and seeds 1 and 2 kept 0 cells
(`accuracy_rows/toy-seed*-world.json`). This bench trains the same NeRF-W on the same world and asks what
density it gives where the exact world has matter. It draws --cells random cells of the accuracy bench's
grid (r_v = 64 over B+), sorts them by the exact occupancy into
    surface   occupied, with a free cell one voxel edge away along some axis (what a camera sees);
    interior  occupied, every axis neighbour occupied (inside a wall or block: no ray constrains it);
    free      not occupied,
and reports the NeRF's density per class (median, 90th and 99th percentile, per scene unit = per metre here),
the share of each class above the volume's threshold, and, threshold-free, the share of surface cells denser
than the free cells' 99th percentile. Arms: `--distortion` weights of mip-NeRF 360's distortion loss
(eq. 15); 0 is the shipped preset, 0.01 mip-NeRF 360's published weight (not tuned here).
    .venv/bin/python bench/volume_diagnosis.py --seed 2 --distortion 0 0.01 --threads 1
Quick check: --quick (tiny sizes, own result file).
Writes bench/results/volume_diagnosis.json (or volume_diagnosis_quick.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from nerf_common import command_line, load_average, machine, print_table, write_result

from lens_core.datasets.toyworld import make_world
from lens_core.lens.presets import lens_preset
from lens_core.lens.volume import planned_grid, scene_density_threshold
from lens_core.nerf.config import preset as nerf_preset
from lens_core.nerf.train import Trainer
from lens_core.nerf.view_renderer import scene_sigma_fn

OccupiedFn = Callable[[np.ndarray], np.ndarray]
"""(N, 3) points -> (N,) True in matter."""


def cell_classes(occupied: OccupiedFn, centres: np.ndarray, spacing: float) -> dict[str, np.ndarray]:
    """(N,) masks "surface", "interior", "free" of (N, 3) cell centres, by the occupancy of the 6 axis neighbours."""
    inside = occupied(centres)  # (N,)
    free_neighbour = np.zeros(len(centres), dtype=bool)
    for offset in np.concatenate([np.eye(3), -np.eye(3)]) * spacing:  # (6, 3)
        free_neighbour |= ~occupied(centres + offset)
    return {"surface": inside & free_neighbour, "interior": inside & ~free_neighbour, "free": ~inside}


def class_figures(density: np.ndarray, classes: dict[str, np.ndarray], threshold: float) -> dict[str, dict]:
    """Per class: cells, density median / p90 / p99, the share above `threshold`; and the surface's share above
    the free cells' 99th percentile (None where a class is empty)."""
    figures: dict[str, dict] = {}
    for name, mask in classes.items():
        values = density[mask]
        quantiles = np.quantile(values, [0.5, 0.9, 0.99]).tolist() if values.size else [None] * 3
        figures[name] = {"cells": int(mask.sum()), "median": quantiles[0], "p90": quantiles[1], "p99": quantiles[2],
                         "share_dense": float(np.mean(values > threshold)) if values.size else None}
    free_p99, surface = figures["free"]["p99"], density[classes["surface"]]
    figures["surface"]["share_above_free_p99"] = (
        None if free_p99 is None or not surface.size else float(np.mean(surface > free_p99)))
    return figures


def run_arm(args: argparse.Namespace, distortion: float, work: Path) -> dict:
    """Train the accuracy bench's toy NeRF-W with this distortion weight and measure its density per cell class."""
    world = make_world("indoor", n_train=args.n_train, n_test=args.n_test, width=80, height=60, seed=args.seed,
                       test_heading="same", test_path="near")
    scene = world.scene()
    base = nerf_preset("fast")
    train = dataclasses.replace(base.train, iterations=args.steps, max_seconds=None, seed=args.seed,
                                lambda_distortion=distortion, checkpoint_every=0)
    folder = work / f"nerf-seed{args.seed}-distortion{distortion:g}"
    trainer = Trainer(scene, base.replace(train=train), out=folder, progress=False)  # folder: its checkpoint
    result = trainer.fit()
    sigma_fn = scene_sigma_fn(trainer.model.eval(), trainer.bounds)  # no_grad inside
    config = lens_preset("indoor", resolution=args.resolution).volume
    grid = planned_grid(scene.camera_centres[scene.indices("train")], config, scene.metric_scale)
    threshold = scene_density_threshold(config, grid.spacing, scene.metric_scale, trainer.bounds.normalization)
    rng = np.random.default_rng(args.seed)
    flat = rng.choice(grid.size, size=min(args.cells, grid.size), replace=False)
    centres = grid.cell_centres(np.stack(np.unravel_index(flat, grid.shape), axis=1))  # (N, 3)
    started = time.perf_counter()
    density = np.asarray(sigma_fn(centres), dtype=np.float64)  # (N,)
    classes = cell_classes(world.occupied, centres, grid.spacing)
    return {"distortion": distortion, "steps": result.steps, "train_seconds": round(result.seconds, 1),
            "test_psnr_db": None if result.eval is None else result.eval.psnr_db,
            "grid": list(grid.shape), "spacing": grid.spacing, "opacity_threshold": config.opacity_threshold,
            "density_threshold": threshold, "query_seconds": round(time.perf_counter() - started, 1),
            "classes": class_figures(density, classes, threshold)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=2, help="world and NeRF-W seed (accuracy's toy seed)")
    parser.add_argument("--distortion", type=float, nargs="+", default=[0.0, 0.01],
                        help="lambda_distortion of each arm")
    parser.add_argument("--steps", type=int, default=600, help="NeRF-W steps (accuracy's default)")
    parser.add_argument("--n-train", type=int, default=60)
    parser.add_argument("--n-test", type=int, default=100)
    parser.add_argument("--resolution", type=int, default=64, help="r_v of the volume grid (accuracy's default)")
    parser.add_argument("--cells", type=int, default=200_000, help="random grid cells queried")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "lens_volume_diagnosis")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks the script")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.n_train, args.n_test, args.cells, args.distortion = 5, 8, 4, 2000, args.distortion[:1]
    torch.set_num_threads(args.threads)
    arms = [run_arm(args, d, args.work) for d in args.distortion]
    rows = [{"lambda_distortion": f"{a['distortion']:g}", "PSNR dB": f"{a['test_psnr_db']:.2f}",
             "threshold": f"{a['density_threshold']:.2f}",
             **{f"{c} median / p99": f"{a['classes'][c]['median']:.3g} / {a['classes'][c]['p99']:.3g}"
                for c in ("surface", "interior", "free")},
             "surface dense": f"{a['classes']['surface']['share_dense']:.3f}",
             "surface > free p99": f"{a['classes']['surface']['share_above_free_p99']:.3f}"} for a in arms]
    print_table(rows, list(rows[0]))
    name = "volume_diagnosis_quick" if args.quick else "volume_diagnosis"
    path = write_result(name, {"machine": machine(args.threads, None), "command": command_line(),
                               "load_average_after": load_average(), "seed": args.seed, "arms": arms})
    print(f"-> {path}")


if __name__ == "__main__":
    main()
