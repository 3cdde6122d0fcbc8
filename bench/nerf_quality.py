"""NeRF-W quality: test-view PSNR after a step budget on tiny-lego and on the toy world.

The `fast` preset (NeRF-W heads on a hash-grid encoding, occupancy-grid marching) trains for the
budget on each scene, then renders every test view of the static scene. Appearance of a
test view: the embedding of the nearest training camera. Goal: >= 22 dB on tiny-lego after
15 minutes on the 2-core development machine; the budget is in steps (1,800 by default, about
15 minutes of today's fast preset on tiny-lego there: 358 steps took 3 minutes in nerf_speed.py),
so a loaded machine takes longer but trains as much.
- tiny-lego: ../shared/data/tiny-lego (100 train / 6 test views, 100 x 100, near 2, far 6).
- toy world: lens_core.datasets.toyworld outdoor preset, seed 0, 100 train / 10 test views
  of 80 x 60 (its exact ray-cast images), default bounds.
`--variants nerf-w,nerf-a` adds the same model without the transient head (NeRF-A).

Full run (about 2 x 15 min on a quiet machine):
    .venv/bin/python bench/nerf_quality.py --steps 1800
Quick check (50 steps per scene):
    .venv/bin/python bench/nerf_quality.py --quick
Writes bench/results/nerf_quality.json (or nerf_quality_quick.json with --quick).
"""

from __future__ import annotations

import argparse
import dataclasses
import os

import torch
from nerf_common import (
    LEGO_FAR,
    LEGO_NEAR,
    command_line,
    machine,
    print_table,
    timed_run,
    tiny_lego,
    use_jemalloc,
    write_result,
)

from lens_core.datasets.toyworld import make_scene
from lens_core.nerf.config import NerfConfig, preset

GOAL_LEGO_DB = 22.0


def scene_config(scene_name: str, variant: str) -> NerfConfig:
    config = preset("fast")
    if variant == "nerf-a":
        config = config.replace(field=dataclasses.replace(config.field, transient_dim=0))
    if scene_name == "tiny-lego":
        config = config.replace(train=dataclasses.replace(config.train, near=LEGO_NEAR, far=LEGO_FAR))
    return config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1800, help="Optimiser steps per scene (the budget).")
    parser.add_argument("--quick", action="store_true", help="50 steps per scene, one test view.")
    parser.add_argument("--variants", default="nerf-w", help="Comma list of nerf-w (NeRF-W) and nerf-a (no transient).")
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads.")
    parser.add_argument("--jemalloc", action="store_true",
                        help="Preload jemalloc (libjemalloc2); measured slower for these small-batch workloads.")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--progress", action="store_true", help="Show training progress bars.")
    args = parser.parse_args()
    allocator = use_jemalloc(args.jemalloc)
    torch.set_num_threads(args.threads)
    steps = 50 if args.quick else args.steps
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = sorted(set(variants) - {"nerf-w", "nerf-a"})
    if unknown:
        parser.error(f"--variants: unknown {unknown}")

    scenes = {
        "tiny-lego": tiny_lego(),
        "toyworld-outdoor": make_scene("outdoor", n_train=100, n_test=10, width=80, height=60, seed=0),
    }
    rows = []
    for scene_name, scene in scenes.items():
        for variant in variants:
            print(f"training {variant} on {scene_name} for {steps} steps ...", flush=True)
            views = 1 if args.quick else len(scene.indices("test"))
            run = timed_run(f"{scene_name}/{variant}", scene, scene_config(scene_name, variant), steps, views,
                            args.device, args.progress)
            rows.append({"scene": scene_name, "variant": variant, **dataclasses.asdict(run)})
    print_table(rows, ["scene", "variant", "steps", "train_rays_per_second", "samples_per_ray", "psnr_db"])
    lego = next(r for r in rows if r["scene"] == "tiny-lego")
    toy = next(r for r in rows if r["scene"] == "toyworld-outdoor")
    payload = {
        "machine": machine(args.threads, allocator),
        "command": command_line(),
        "steps_per_scene": steps,
        "psnr_db": lego["psnr_db"],
        "psnr_db_toyworld": toy["psnr_db"],
        "goal_psnr_db": GOAL_LEGO_DB,
        "meets_goal": bool(lego["psnr_db"] >= GOAL_LEGO_DB),
        "quick": args.quick,
        "rows": rows,
    }
    path = write_result("nerf_quality_quick" if args.quick else "nerf_quality", payload)
    print(f"tiny-lego {lego['psnr_db']:.2f} dB (goal {GOAL_LEGO_DB} dB), toy world {toy['psnr_db']:.2f} dB -> {path}")


if __name__ == "__main__":
    main()
