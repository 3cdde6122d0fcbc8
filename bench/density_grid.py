"""One density query per checkpoint, two uses (issue #20): what the stored density grid saves a job, and costs.

After training, `train_nerf_stage` queries the NeRF-W's static density once on a 128^3 cube over its box
(2 x the fast preset's 64^3 occupancy grid; lens_core.nerf.density_grid) and stores it with the checkpoint.
Render workers install it as their occupancy (each renderer cell the largest of its 8 samples) and the poses
stage builds the LENS volume from it by lookup instead of r_v^3 network queries. This bench trains the fast
preset for --steps on one scene and measures, in the same run:
  grid       seconds to query and store the grid (paid once per checkpoint);
  volume     the LENS volume (indoor preset, r_v = --resolution) by network queries and by grid lookup:
             seconds, dense cells, the Jaccard index of the two dense sets; on the toy world both against the
             exact occupancy (precision, recall), and the same for the exact world's density put through a
             grid of the same resolution (what the lookup's cells alone cost, without the NeRF's fog);
  render     the trainer's held-out views with the trained occupancy and with the installed grid:
             rays/s, PSNR, occupied fraction (the grid max-pooled, the default, and mean-pooled, reported
             beside it: chosen after the first run had shown max pooling slower);
  per job    seconds saved by a job that plans and renders --job-views views at --job-size (the accuracy
             bench's 600 views at 40x30): volume seconds saved + render seconds saved; and the grid's cost.
    .venv/bin/python bench/density_grid.py --scene toy --seed 2 --threads 1
    .venv/bin/python bench/density_grid.py --scene seven --threads 1
Writes bench/results/density_grid_<scene>.json (--quick: tiny sizes, density_grid_quick.json).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import torch
from nerf_common import command_line, load_average, machine, materialised, print_table, write_result

from lens_core.datasets import load_scene
from lens_core.datasets.toyworld import make_world
from lens_core.lens.presets import lens_preset
from lens_core.lens.volume import build_density_volume, occupancy_agreement
from lens_core.nerf.config import preset as nerf_preset
from lens_core.nerf.density_grid import install_occupancy, query_density_grid, sample_density_grid
from lens_core.nerf.train import Trainer
from lens_core.nerf.view_renderer import scene_sigma_fn
from lens_core.stage_functions import DENSITY_GRID_FACTOR

SEVEN_SCENES = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen-subset"


def jaccard(a, b) -> float:
    """|A and B| / |A or B| of two sets of voxel indices (1 for two empty sets)."""
    a, b = {tuple(v) for v in a.voxel_indices}, {tuple(v) for v in b.voxel_indices}
    return 1.0 if not (a or b) else len(a & b) / len(a | b)


def per_job(views: int, size: tuple[int, int], volume_s: float, lookup_s: float, trained_rays_per_s: float,
            grid_rays_per_s: float, grid_s: float) -> dict:
    """Seconds a job of `views` views of `size` (width, height) saves with the stored grid: the volume's
    (network queries - lookups) plus its renders' (rays / trained rays/s - rays / grid rays/s); the grid's own
    seconds are paid once per checkpoint, whatever the number of jobs."""
    rays = views * size[0] * size[1]
    render_saved = rays / trained_rays_per_s - rays / grid_rays_per_s
    return {"views": views, "size": list(size), "volume_seconds_saved": round(volume_s - lookup_s, 1),
            "render_seconds_saved": round(render_saved, 1),
            "seconds_saved": round(volume_s - lookup_s + render_saved, 1),
            "grid_seconds_once_per_checkpoint": round(grid_s, 1)}


def timed_volume(sigma_fn, scene, config, normalization) -> tuple[object, float]:
    began = time.perf_counter()
    train = scene.indices("train")
    volume = build_density_volume(sigma_fn, scene.camera_centres[train], config, scene.metric_scale, progress=False,
                                  nerf_normalization=normalization)
    return volume, time.perf_counter() - began


def render_held_out(trainer: Trainer) -> dict:
    """The trainer's held-out evaluation (its views at its downscale, the evaluation appearance): rays/s and PSNR."""
    downscale = trainer.config.train.downscale
    frames = trainer.evaluation_frames()
    rays = sum((trainer.scene.intrinsics[int(i)].width // downscale) * (trainer.scene.intrinsics[int(i)].height
                                                                         // downscale) for i in frames)
    began = time.perf_counter()
    result = trainer.evaluate()
    seconds = time.perf_counter() - began
    return {"views": len(frames), "seconds": round(seconds, 2), "rays_per_s": round(rays / seconds, 1),
            "psnr_db": round(result.psnr_db, 2),
            "occupied_fraction": round(trainer.model.occupancy.occupied_fraction, 4)}


def render_held_out_with(trainer: Trainer, grid, pooling: str) -> dict:
    """render_held_out with the grid installed by `pooling`."""
    install_occupancy(trainer.model, grid, pooling)
    return render_held_out(trainer)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", choices=("toy", "seven"), default="toy")
    parser.add_argument("--seed", type=int, default=2)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--resolution", type=int, default=64, help="r_v of the LENS volume (the accuracy bench's)")
    parser.add_argument("--job-views", type=int, default=600)
    parser.add_argument("--job-size", type=int, nargs=2, default=[40, 30], metavar=("W", "H"))
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="a checkpoint of this scene's NeRF-W (e.g. the accuracy bench's in --work) instead of "
                             "training one; its steps are read from it")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    name = f"density_grid_{args.scene}"
    n_train, n_test = 60, 100
    if args.quick:
        name, args.steps, args.resolution, n_train, n_test = "density_grid_quick", 30, 16, 12, 4
    world = None
    if args.scene == "toy":
        world = make_world("indoor", n_train=n_train, n_test=n_test, width=80, height=60, seed=args.seed,
                           test_heading="same", test_path="near")
        scene = materialised(world.scene())
        downscale = 1
    else:
        scene, downscale = load_scene(SEVEN_SCENES), 4
    base = nerf_preset("fast")
    train = dataclasses.replace(base.train, iterations=args.steps, max_seconds=None, seed=args.seed,
                                downscale=downscale, checkpoint_every=0)
    with tempfile.TemporaryDirectory() as work:
        if args.checkpoint is None:
            trainer = Trainer(scene, base.replace(train=train), out=Path(work) / "nerf", progress=False)
            trainer.fit()
        else:
            trainer = Trainer.resume(args.checkpoint, scene, base.replace(train=train), out=Path(work) / "nerf",
                                     progress=False)
    steps = trainer.step
    model, bounds = trainer.model.eval(), trainer.bounds
    trained_occupancy = (model.occupancy.density.clone(), model.occupancy.occupancy.clone())

    began = time.perf_counter()
    grid = query_density_grid(model, DENSITY_GRID_FACTOR * model.occupancy.resolution, step=steps, seed=args.seed)
    grid_seconds = time.perf_counter() - began

    config = lens_preset("indoor", resolution=args.resolution).volume
    normalization = bounds.normalization
    direct, direct_s = timed_volume(scene_sigma_fn(model, bounds), scene, config, normalization)
    looked_up, lookup_s = timed_volume(grid.scene_sigma_fn(normalization), scene, config, normalization)
    volume = {"direct": {"seconds": round(direct_s, 2), "dense_cells": len(direct),
                         "queries": direct.grid.size},
              "grid_lookup": {"seconds": round(lookup_s, 2), "dense_cells": len(looked_up)},
              "jaccard_direct_vs_lookup": round(jaccard(direct, looked_up), 4), "grid_shape": list(direct.grid.shape),
              "cell_m": direct.grid.spacing * (scene.metric_scale or 1.0),
              "grid_cell_m": float((grid.aabb[3] - grid.aabb[0]) / grid.resolution / normalization.scale
                                   * (scene.metric_scale or 1.0))}
    if world is not None:
        volume["direct"]["vs_exact"] = occupancy_agreement(direct, world.occupied).as_dict()
        volume["grid_lookup"]["vs_exact"] = occupancy_agreement(looked_up, world.occupied).as_dict()

        def exact_nerf(points_nerf: torch.Tensor) -> torch.Tensor:  # the world's density per NeRF unit
            scene_points = normalization.points_from_nerf(points_nerf.double().cpu().numpy())
            return torch.as_tensor(world.sigma_fn(scene_points) / normalization.scale)

        exact_grid = sample_density_grid(exact_nerf, grid.aabb, grid.resolution, seed=args.seed)
        exact_direct, _ = timed_volume(world.sigma_fn, scene, config, None)
        exact_lookup, _ = timed_volume(exact_grid.scene_sigma_fn(normalization), scene, config, None)
        volume["exact_density"] = {
            "direct": {"dense_cells": len(exact_direct), **occupancy_agreement(exact_direct, world.occupied).as_dict()},
            "grid_lookup": {"dense_cells": len(exact_lookup),
                            **occupancy_agreement(exact_lookup, world.occupied).as_dict()},
            "jaccard_direct_vs_lookup": round(jaccard(exact_direct, exact_lookup), 4)}

    render_trained = render_held_out(trainer)
    render_mean = {**render_held_out_with(trainer, grid, "mean"), "pooling": "mean (reported beside the default)"}
    installed_fraction = install_occupancy(model, grid)
    render_grid = render_held_out(trainer)
    model.occupancy.density.copy_(trained_occupancy[0])
    model.occupancy.occupancy.copy_(trained_occupancy[1])

    job = per_job(args.job_views, tuple(args.job_size), direct_s, lookup_s, render_trained["rays_per_s"],
                  render_grid["rays_per_s"], grid_seconds)
    rows = [
        {"what": "grid query (once per checkpoint)", "seconds": f"{grid_seconds:.1f}",
         "figure": f"{grid.resolution}^3 cells"},
        {"what": "LENS volume, network queries", "seconds": f"{direct_s:.1f}", "figure": f"{len(direct)} dense"},
        {"what": "LENS volume, grid lookup", "seconds": f"{lookup_s:.1f}",
         "figure": f"{len(looked_up)} dense, Jaccard {volume['jaccard_direct_vs_lookup']:.2f}"},
        {"what": "render, trained occupancy", "seconds": f"{render_trained['seconds']:.1f}",
         "figure": f"{render_trained['rays_per_s']:.0f} rays/s, {render_trained['psnr_db']} dB, "
                   f"{100 * render_trained['occupied_fraction']:.1f}% occupied"},
        {"what": "render, installed grid", "seconds": f"{render_grid['seconds']:.1f}",
         "figure": f"{render_grid['rays_per_s']:.0f} rays/s, {render_grid['psnr_db']} dB, "
                   f"{100 * installed_fraction:.1f}% occupied"},
        {"what": "render, installed grid mean-pooled", "seconds": f"{render_mean['seconds']:.1f}",
         "figure": f"{render_mean['rays_per_s']:.0f} rays/s, {render_mean['psnr_db']} dB, "
                   f"{100 * render_mean['occupied_fraction']:.1f}% occupied"},
        {"what": f"per job ({args.job_views} views at {args.job_size[0]}x{args.job_size[1]})",
         "seconds": f"{job['seconds_saved']:.1f}", "figure": "saved (volume + render)"},
    ]
    print_table(rows, ["what", "seconds", "figure"])
    payload = {"scene": scene.name, "seed": args.seed, "nerf_steps": steps,
               "checkpoint": None if args.checkpoint is None else "the accuracy bench's (--checkpoint)",
               "grid": {"resolution": grid.resolution, "seconds": round(grid_seconds, 1),
                        "factor_over_occupancy": DENSITY_GRID_FACTOR},
               "volume": volume, "render": {"trained_occupancy": render_trained,
                                            "installed_grid": render_grid,
                                            "installed_grid_mean_pooled": render_mean},
               "per_job": job, "ratio_render_rays_per_s_grid_over_trained": round(
                   render_grid["rays_per_s"] / render_trained["rays_per_s"], 3),
               "machine": machine(args.threads, None), "load_average": load_average(), "command": command_line()}
    print(f"wrote {write_result(name, payload)}")


if __name__ == "__main__":
    main()
