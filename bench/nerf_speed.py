"""NeRF-W speed: vanilla (nerf_pl defaults) against the fast path, same scene, same run.

Both configurations train on tiny-lego (../shared/data, 100 views of 100 x 100, near 2,
far 6) for step budgets that took the same wall time on the quiet 2-core development machine
(3 minutes: 24 vanilla steps, 358 fast steps), then render the same held-out test views. Budgets
are steps so that a loaded machine changes the times, not the PSNR.
Reported per configuration: training rays/s (including occupancy-grid updates), rendering
rays/s, field evaluations per ray, and test-view PSNR after those budgets.
- vanilla: the `paper` preset = nerf_pl PhotoTourism defaults (8 x 256 MLP, skip at 4,
  N_a = 48, N_tau = 16, 64 coarse + 64 fine samples, batch 1024, Adam 5e-4), float32.
- fast: the `fast` preset (the same NeRF-W heads on a hash-grid encoding with a one-layer
  64-wide trunk, one field, occupancy grid with empty-space skipping and early ray
  termination, batch 2048, Adam 1e-2).
Goal: fast >= 20x vanilla in rays/s at equal or better PSNR.

Full run (about 2 x 3 min training + rendering on a quiet machine):
    .venv/bin/python bench/nerf_speed.py --eval-views 3
Longer (about 2 x 15 min): --vanilla-steps 120 --fast-steps 1800
Quick check (a few steps):
    .venv/bin/python bench/nerf_speed.py --quick
Writes bench/results/nerf_speed.json (or nerf_speed_quick.json with --quick).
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

from lens_core.nerf.config import preset

GOAL_SPEEDUP = 20.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vanilla-steps", type=int, default=24, help="Steps of the paper preset (3 quiet minutes).")
    parser.add_argument("--fast-steps", type=int, default=358, help="Steps of the fast preset (3 quiet minutes).")
    parser.add_argument("--quick", action="store_true", help="4 vanilla and 60 fast steps, one test view.")
    parser.add_argument("--eval-views", type=int, default=6, help="Test views rendered and scored.")
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads.")
    parser.add_argument("--jemalloc", action="store_true",
                        help="Preload jemalloc (libjemalloc2); measured slower for these small-batch workloads.")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--progress", action="store_true", help="Show training progress bars.")
    args = parser.parse_args()
    allocator = use_jemalloc(args.jemalloc)
    torch.set_num_threads(args.threads)
    budgets = {"vanilla": 4 if args.quick else args.vanilla_steps, "fast": 60 if args.quick else args.fast_steps}
    eval_views = 1 if args.quick else args.eval_views

    scene = tiny_lego()
    rows = []
    for name in ("vanilla", "fast"):
        config = preset("paper" if name == "vanilla" else "fast")
        config = config.replace(train=dataclasses.replace(config.train, near=LEGO_NEAR, far=LEGO_FAR))
        print(f"training {name} ({config.preset} preset) for {budgets[name]} steps ...", flush=True)
        rows.append(dataclasses.asdict(timed_run(name, scene, config, budgets[name], eval_views, args.device,
                                                 args.progress)))
    vanilla, fast = rows
    print_table(rows, ["name", "steps", "train_rays_per_second", "render_rays_per_second", "samples_per_ray",
                       "psnr_db"])
    train_ratio = fast["train_rays_per_second"] / vanilla["train_rays_per_second"]
    render_ratio = fast["render_rays_per_second"] / vanilla["render_rays_per_second"]
    payload = {
        "machine": machine(args.threads, allocator),
        "command": command_line(),
        "scene": "tiny-lego (100 train / 6 test views, 100 x 100)",
        "steps_per_configuration": budgets,
        "train_speedup_ratio": round(train_ratio, 2),
        "render_speedup_ratio": round(render_ratio, 2),
        "psnr_db": fast["psnr_db"],
        "psnr_db_vanilla": vanilla["psnr_db"],
        "goal_speedup_ratio": GOAL_SPEEDUP,
        "meets_goal": bool(min(train_ratio, render_ratio) >= GOAL_SPEEDUP and fast["psnr_db"] >= vanilla["psnr_db"]),
        "quick": args.quick,
        "rows": rows,
    }
    path = write_result("nerf_speed_quick" if args.quick else "nerf_speed", payload)
    print(f"train speed-up {train_ratio:.1f}x, render speed-up {render_ratio:.1f}x; PSNR fast {fast['psnr_db']:.2f} "
          f"dB vs vanilla {vanilla['psnr_db']:.2f} dB -> {path}")


if __name__ == "__main__":
    main()
