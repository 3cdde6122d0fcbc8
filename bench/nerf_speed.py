"""NeRF-W speed: vanilla (nerf_pl's NeRF-W sample counts) against the fast path, same scene, same run.

Both configurations train on tiny-lego (../shared/data, 100 views of 100 x 100, near 2, far 6) for
a budget in optimiser steps (so a loaded machine changes the times, not the PSNR), then render the
same held-out test views. Each configuration runs --repeats times with seeds seed, seed+1, ...
(vanilla and fast interleaved, so a change of machine load hits both); every figure is reported
as mean, min and max over the repeats.
- vanilla: the `paper` preset (nerf_pl PhotoTourism defaults: 8 x 256 MLP, skip at 4, N_a = 48,
  N_tau = 16, batch 1024, Adam 5e-4, float32) with nerf_pl's NeRF-W sample counts: 64 coarse +
  128 fine. kwea123/nerf_pl's NeRF-W `opt.py` (nerfw branch) defaults to N_samples 64 and
  N_importance 128 (vanilla NeRF's N_c = 64, N_f = 128); its README's PhotoTourism example passes
  `--N_importance 64 --N_samples 64`, which is what the `paper` preset keeps. --vanilla-fine 64
  measures that one instead. Field evaluations per ray: 64 coarse + (64 + 128) fine = 256.
- fast: the `fast` preset as shipped (the same NeRF-W heads on a hash-grid encoding with a one-layer
  64-wide trunk, one field, occupancy grid with empty-space skipping and early ray termination,
  dynamic batch of about 2^15 samples per step, Adam 1e-2).

Figures per configuration (each a mean [min, max] over the repeats):
- train_rays_per_second: training rays over training seconds at the fixed step budget. Training
  seconds count optimiser steps and occupancy-grid updates, never the held-out evaluations.
  Under the fast preset's dynamic batch the rays per step grow as the grid empties, so this figure
  depends on the budget in steps: compare configurations at the same steps only.
- render_rays_per_second: rays of the held-out views rendered after the budget over their time.
- samples_per_ray: field evaluations per training ray (coarse + fine; marched samples kept by the grid).
- psnr_db: held-out PSNR (pooled squared error of the test views) after the budget.
- seconds_to_target / steps_to_target: held-out PSNR is scored on the same views every --eval-every
  steps during training (--vanilla-eval-every for vanilla; 0: only after the budget); the training
  seconds and steps of the first evaluation at or above --target-psnr (20 dB on tiny-lego), else
  null. The resolution is the evaluation interval.
Comparison (per repeat pair, then mean [min, max]): train and render speed-up ratios (fast / vanilla
rays/s), and PSNR at equal wall time: vanilla's PSNR after its budget against fast's PSNR at the last
evaluation within vanilla's training seconds (read from fast's evaluation history; when fast's whole
budget took less time, its final PSNR, i.e. at fewer seconds).
Goal: fast >= 20x vanilla in training and in rendering rays/s, and a higher PSNR at equal wall time;
meets_goal judges the means, meets_goal_every_repeat the worst repeat.

Full run (3 repeats of 24 vanilla and 400 fast steps, 3 views):
    .venv/bin/python bench/nerf_speed.py --threads 1 --repeats 3
The committed result (29 minutes on the 2-core development machine, one torch thread, load average about 2:
one other benchmark on the second core; vanilla's rays/s do not depend on its budget, so 8 steps stand in for 24):
    .venv/bin/python bench/nerf_speed.py --threads 1 --repeats 3 --vanilla-steps 8 --fast-steps 400 \
        --eval-every 25 --eval-views 2
Quick check (a few steps, one view, one repeat):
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
    load_average,
    machine,
    print_table,
    psnr_at_seconds,
    spread,
    summarise,
    summary_row,
    timed_run,
    tiny_lego,
    use_jemalloc,
    write_result,
)

from lens_core.nerf.config import NerfConfig, preset

GOAL_SPEEDUP = 20.0
TABLE_COLUMNS = ["name", "train_rays_per_second", "render_rays_per_second", "samples_per_ray", "psnr_db",
                 "seconds_to_target", "steps_to_target", "train_seconds"]


def lego_config(name: str, vanilla_fine: int) -> NerfConfig:
    """The paper preset with `vanilla_fine` fine samples, or the fast preset; lego's near/far either way."""
    config = preset("paper" if name == "vanilla" else "fast")
    if name == "vanilla":
        config = config.replace(sampling=dataclasses.replace(config.sampling, fine_samples=vanilla_fine))
    return config.replace(train=dataclasses.replace(config.train, near=LEGO_NEAR, far=LEGO_FAR))


def compare(vanilla: dict, fast: dict) -> dict:
    """Speed-up ratios and PSNR at equal wall time of one repeat pair."""
    at = psnr_at_seconds(fast["history"], vanilla["train_seconds"])
    return {
        "seed": fast["seed"],
        "train_speedup_ratio": round(fast["train_rays_per_second"] / vanilla["train_rays_per_second"], 2),
        "render_speedup_ratio": round(fast["render_rays_per_second"] / vanilla["render_rays_per_second"], 2),
        "equal_time_seconds": vanilla["train_seconds"],
        "vanilla_psnr_db": vanilla["psnr_db"],
        "fast_psnr_db_at_equal_time": None if at is None else at["psnr_db"],
        "fast_step_at_equal_time": None if at is None else int(at["step"]),
        "fast_seconds_at_equal_time": None if at is None else at["seconds"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vanilla-steps", type=int, default=24, help="Steps of the vanilla configuration.")
    parser.add_argument("--fast-steps", type=int, default=400, help="Steps of the fast preset.")
    parser.add_argument("--vanilla-fine", type=int, default=128,
                        help="Fine samples of vanilla (nerf_pl NeRF-W opt.py default 128; the paper preset has 64).")
    parser.add_argument("--repeats", type=int, default=3, help="Runs per configuration, seeds seed, seed+1, ...")
    parser.add_argument("--seed", type=int, default=0, help="Seed of the first repeat.")
    parser.add_argument("--eval-every", type=int, default=25, help="Fast: steps between held-out evaluations.")
    parser.add_argument("--vanilla-eval-every", type=int, default=0,
                        help="Vanilla: steps between held-out evaluations (0: after the budget only; one takes "
                             "minutes on a CPU).")
    parser.add_argument("--target-psnr", type=float, default=20.0, help="Target held-out PSNR (dB) for the time "
                                                                         "to target.")
    parser.add_argument("--quick", action="store_true", help="2 vanilla and 40 fast steps, one view, one repeat.")
    parser.add_argument("--eval-views", type=int, default=3, help="Test views rendered and scored.")
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads.")
    parser.add_argument("--jemalloc", action="store_true",
                        help="Preload jemalloc (libjemalloc2); measured slower for these small-batch workloads.")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--progress", action="store_true", help="Show training progress bars.")
    args = parser.parse_args()
    allocator = use_jemalloc(args.jemalloc)
    torch.set_num_threads(args.threads)
    budgets = {"vanilla": 2 if args.quick else args.vanilla_steps, "fast": 40 if args.quick else args.fast_steps}
    eval_every = {"vanilla": args.vanilla_eval_every, "fast": 20 if args.quick else args.eval_every}
    eval_views = 1 if args.quick else args.eval_views
    repeats = 1 if args.quick else args.repeats

    load_at_start = load_average()
    scene = tiny_lego()
    runs: dict[str, list[dict]] = {"vanilla": [], "fast": []}
    for r in range(repeats):
        for name in ("vanilla", "fast"):
            config = lego_config(name, args.vanilla_fine)
            print(f"repeat {r + 1}/{repeats}: training {name} ({config.preset} preset) for {budgets[name]} steps, "
                  f"seed {args.seed + r} ...", flush=True)
            run = dataclasses.asdict(timed_run(name, scene, config, budgets[name], eval_views, args.device,
                                               args.progress, seed=args.seed + r, eval_every=eval_every[name],
                                               target_psnr_db=args.target_psnr))
            print(f"  {run['train_seconds']} s, {run['train_rays_per_second']} train rays/s, "
                  f"{run['render_rays_per_second']} render rays/s, {run['psnr_db']} dB", flush=True)
            runs[name].append(run)
    summaries = {name: summarise(rs) for name, rs in runs.items()}
    pairs = [compare(v, f) for v, f in zip(runs["vanilla"], runs["fast"], strict=True)]
    comparison = {key: spread([p[key] for p in pairs]) for key in
                  ("train_speedup_ratio", "render_speedup_ratio", "vanilla_psnr_db", "fast_psnr_db_at_equal_time")}
    print_table([summary_row(n, s, repeats) for n, s in summaries.items()], TABLE_COLUMNS)
    train_ratio, render_ratio = comparison["train_speedup_ratio"], comparison["render_speedup_ratio"]
    psnr_wins = [p["fast_psnr_db_at_equal_time"] is not None and p["fast_psnr_db_at_equal_time"] > p["vanilla_psnr_db"]
                 for p in pairs]
    mean_wins = (comparison["fast_psnr_db_at_equal_time"]["mean"] or 0.0) > comparison["vanilla_psnr_db"]["mean"]
    payload = {
        "machine": machine(args.threads, allocator),
        "command": command_line(),
        "load_average_start_end": [load_at_start, load_average()],
        "scene": "tiny-lego (100 train / 6 test views, 100 x 100)",
        "vanilla": f"paper preset with 64 coarse + {args.vanilla_fine} fine samples (kwea123/nerf_pl NeRF-W opt.py "
                   "defaults: N_samples 64, N_importance 128; its README's PhotoTourism example and the paper "
                   "preset use 64 + 64)",
        "steps_per_configuration": budgets,
        "eval_every": eval_every,
        "eval_views": eval_views,
        "repeats": repeats,
        "seeds": [args.seed + r for r in range(repeats)],
        "target_psnr_db": args.target_psnr,
        "train_speedup_ratio": train_ratio["mean"],
        "render_speedup_ratio": render_ratio["mean"],
        "psnr_db": summaries["fast"]["psnr_db"]["mean"],
        "psnr_db_vanilla": summaries["vanilla"]["psnr_db"]["mean"],
        "comparison": comparison,
        "pairs": pairs,
        "goal_speedup_ratio": GOAL_SPEEDUP,
        "meets_goal": bool(min(train_ratio["mean"], render_ratio["mean"]) >= GOAL_SPEEDUP and mean_wins),
        "meets_goal_every_repeat": bool(min(train_ratio["min"], render_ratio["min"]) >= GOAL_SPEEDUP
                                        and all(psnr_wins)),
        "quick": args.quick,
        "summaries": summaries,
        "rows": [run for r in range(repeats) for run in (runs["vanilla"][r], runs["fast"][r])],
    }
    path = write_result("nerf_speed_quick" if args.quick else "nerf_speed", payload)
    print(f"train speed-up {train_ratio['mean']}x [{train_ratio['min']}, {train_ratio['max']}], render speed-up "
          f"{render_ratio['mean']}x [{render_ratio['min']}, {render_ratio['max']}]; at vanilla's "
          f"{summaries['vanilla']['train_seconds']['mean']} training seconds: fast "
          f"{comparison['fast_psnr_db_at_equal_time']['mean']} dB vs vanilla {comparison['vanilla_psnr_db']['mean']} "
          f"dB; meets goal: {payload['meets_goal']} (every repeat: {payload['meets_goal_every_repeat']}) -> {path}")


if __name__ == "__main__":
    main()
