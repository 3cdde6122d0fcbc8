"""NeRF-W fast preset: ablation of the three changes of session 2's retune, on tiny-lego and the indoor toy world.

Rows (each the `fast` preset with one change reverted alone, as in `--variants`):
- fast: the preset as shipped (dynamic batch of 2^15 samples per step, occupancy grid refreshed every
  8 steps with decay 0.5 and 4 warm-up updates, 256 march steps in blocks of 16).
- fixed-batch: no dynamic batch, a fixed --fixed-batch rays per step (default 2048, session 1's batch).
- old-refresh: the OccupancyConfig defaults for the refresh: every 16 steps, decay 0.95, 16 warm-up updates.
- old-march: the SamplingConfig defaults for marching: 512 steps across the grid's diagonal, blocks of 32.
- session1 (opt-in): session 1's preset (fixed 2048 rays, refresh every 32 steps with decay 0.95 and 4
  warm-up updates, 384 march steps in blocks of 16), which nerf_speed measured at 48x vanilla.
Scenes:
- tiny-lego: ../shared/data/tiny-lego (100 train / 6 test views, 100 x 100, near 2, far 6); target 20 dB.
- toyworld-indoor: lens_core.datasets.toyworld indoor preset, seed 0, 100 train / 10 test views of
  80 x 60 (its exact ray-cast images, loaded once), default bounds; target --toy-target dB.
Columns as in bench/nerf_speed.py (each a mean [min, max] over --repeats seeds): training and rendering
rays/s at the fixed step budget, samples per training ray, held-out PSNR after the budget, training
seconds and steps to the target PSNR (evaluated every --eval-every steps, outside the training time),
the grid's occupied fraction. On tiny-lego each row is also set against the vanilla configuration of
bench/results/nerf_speed.json (when it exists and is not a quick run; measured in an earlier process,
so a change of machine load between the two runs shifts the ratios): train and render speed-up
ratios of the means, and the row's PSNR at vanilla's mean training seconds (from its evaluation history).

The results file is rewritten after every run ("complete": false until the last), so a run cut short
keeps its finished rows; --keep-earlier keeps the file's rows of other scenes and variants (each row
names the command that measured it), so a table can be completed in several runs.

Run after bench/nerf_speed.py with the same seeds, budget and evaluation (its fast runs are the tiny-lego
fast row; on the 2-core development machine with --threads 1 and other work on the other core, about
10 minutes a row on tiny-lego):
    .venv/bin/python bench/nerf_ablation.py --threads 1 --repeats 1 --eval-views 2 --shipped-from-speed
The committed result (session 7, one torch thread, load average about 4 from other work): seed 2, where
nerf_speed's shipped fast run on tiny-lego failed (12.6 dB, grid 79% occupied), stopped after the
fixed-batch row for lack of time; then the toy world at 200 steps, seed 0; then old-refresh on tiny-lego,
seed 2 (old-march on tiny-lego was not run):
    .venv/bin/python bench/nerf_ablation.py --threads 1 --repeats 1 --seed 2 --eval-views 2 --shipped-from-speed
    .venv/bin/python bench/nerf_ablation.py --threads 1 --repeats 1 --seed 0 --eval-views 2 \
        --scenes toyworld-indoor --toy-steps 200 --keep-earlier
    .venv/bin/python bench/nerf_ablation.py --threads 1 --repeats 1 --seed 2 --eval-views 2 \
        --scenes tiny-lego --variants old-refresh --keep-earlier
Quick check (a few steps, one view):
    .venv/bin/python bench/nerf_ablation.py --quick
Writes bench/results/nerf_ablation.json (or nerf_ablation_quick.json with --quick).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from collections.abc import Callable
from pathlib import Path

import torch
from nerf_common import (
    LEGO_FAR,
    LEGO_NEAR,
    RESULTS,
    command_line,
    load_average,
    machine,
    materialised,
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

from lens_core.datasets.toyworld import make_scene
from lens_core.nerf.config import NerfConfig, preset

VARIANTS = ("fast", "fixed-batch", "old-refresh", "old-march", "session1")
TABLE_COLUMNS = ["name", "train_rays_per_second", "render_rays_per_second", "samples_per_ray", "psnr_db",
                 "seconds_to_target", "steps_to_target", "train_seconds", "occupied_fraction"]


def variant_config(variant: str, fixed_batch: int) -> NerfConfig:
    """The fast preset with one change of the retune reverted (or session 1's preset)."""
    config = preset("fast")
    s, o, t = config.sampling, config.occupancy, config.train
    changes: dict[str, Callable[[], NerfConfig]] = {
        "fast": lambda: config,
        "fixed-batch": lambda: config.replace(train=dataclasses.replace(t, target_samples=None,
                                                                        batch_rays=fixed_batch)),
        "old-refresh": lambda: config.replace(occupancy=dataclasses.replace(o, update_every=16, ema_decay=0.95,
                                                                            warmup_updates=16)),
        "old-march": lambda: config.replace(sampling=dataclasses.replace(s, march_steps=512, march_block=32)),
        "session1": lambda: config.replace(
            train=dataclasses.replace(t, target_samples=None, batch_rays=2048),
            occupancy=dataclasses.replace(o, update_every=32, ema_decay=0.95, warmup_updates=4),
            sampling=dataclasses.replace(s, march_steps=384, march_block=16)),
    }
    return changes[variant]()


def vanilla_reference(quick: bool) -> dict | None:
    """nerf_speed.json's vanilla summary (None when missing or a quick run, or for a quick ablation)."""
    path = RESULTS / "nerf_speed.json"
    if quick or not path.is_file():
        return None
    data = json.loads(path.read_text())
    if data.get("quick") or "summaries" not in data:
        return None
    return {"file": "bench/results/nerf_speed.json", "command": data["command"], "vanilla": data["vanilla"],
            "steps": data["steps_per_configuration"]["vanilla"], **data["summaries"]["vanilla"]}


def speed_runs(steps: int, eval_every: int, eval_views: int, seeds: list[int]) -> list[dict] | None:
    """nerf_speed.json's runs of the shipped fast preset when they match this budget, evaluation and seeds."""
    path = RESULTS / "nerf_speed.json"
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    runs = {r["seed"]: r for r in data.get("rows", []) if r.get("name") == "fast"}
    if data.get("quick") or data.get("eval_views") != eval_views or not set(seeds) <= set(runs):
        return None
    chosen = [runs[s] for s in seeds]
    return chosen if all(r["steps"] == steps and r["eval_every"] == eval_every for r in chosen) else None


def against_vanilla(runs: list[dict], summary: dict, vanilla: dict) -> dict:
    """Speed-up ratios of the means and PSNR at vanilla's mean training seconds (per repeat, then spread)."""
    seconds = vanilla["train_seconds"]["mean"]
    at = [psnr_at_seconds(r["history"], seconds) for r in runs]
    return {
        "train_speedup_ratio": round(summary["train_rays_per_second"]["mean"]
                                     / vanilla["train_rays_per_second"]["mean"], 2),
        "render_speedup_ratio": round(summary["render_rays_per_second"]["mean"]
                                      / vanilla["render_rays_per_second"]["mean"], 2),
        "equal_time_seconds": seconds,
        "vanilla_psnr_db": vanilla["psnr_db"]["mean"],
        "psnr_db_at_equal_time": spread([None if a is None else a["psnr_db"] for a in at]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", default="fast,fixed-batch,old-refresh,old-march",
                        help=f"Comma list of {', '.join(VARIANTS)}.")
    parser.add_argument("--scenes", default="tiny-lego,toyworld-indoor", help="Comma list of tiny-lego, "
                                                                             "toyworld-indoor.")
    parser.add_argument("--lego-steps", type=int, default=400, help="Steps per row on tiny-lego.")
    parser.add_argument("--toy-steps", type=int, default=300, help="Steps per row on the indoor toy world.")
    parser.add_argument("--lego-target", type=float, default=20.0, help="Target held-out PSNR (dB) on tiny-lego.")
    parser.add_argument("--toy-target", type=float, default=18.0, help="Target held-out PSNR (dB) on the toy world.")
    parser.add_argument("--fixed-batch", type=int, default=2048, help="Rays per step of the fixed-batch row.")
    parser.add_argument("--repeats", type=int, default=3, help="Runs per row, seeds seed, seed+1, ...")
    parser.add_argument("--seed", type=int, default=0, help="Seed of the first repeat.")
    parser.add_argument("--eval-every", type=int, default=25, help="Steps between held-out evaluations.")
    parser.add_argument("--eval-views", type=int, default=3, help="Test views rendered and scored.")
    parser.add_argument("--shipped-from-speed", action="store_true",
                        help="On tiny-lego, take the fast row's runs from bench/results/nerf_speed.json when its "
                             "budget, evaluation and seeds match (the same configuration: saves its training).")
    parser.add_argument("--keep-earlier", action="store_true",
                        help="Keep the rows (scene, variant) not run now from the existing results file; each row "
                             "names the command that measured it.")
    parser.add_argument("--quick", action="store_true", help="20 steps per row, one view, one repeat.")
    parser.add_argument("--threads", type=int, default=os.cpu_count(), help="torch threads.")
    parser.add_argument("--jemalloc", action="store_true", help="Preload jemalloc (libjemalloc2).")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--progress", action="store_true", help="Show training progress bars.")
    args = parser.parse_args()
    allocator = use_jemalloc(args.jemalloc)
    torch.set_num_threads(args.threads)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    scene_names = [s.strip() for s in args.scenes.split(",") if s.strip()]
    bad = sorted(set(variants) - set(VARIANTS)) + sorted(set(scene_names) - {"tiny-lego", "toyworld-indoor"})
    if bad:
        parser.error(f"unknown variant(s) or scene(s) {bad}")
    repeats = 1 if args.quick else args.repeats
    eval_views = 1 if args.quick else args.eval_views
    eval_every = 10 if args.quick else args.eval_every
    steps = {"tiny-lego": 20 if args.quick else args.lego_steps,
             "toyworld-indoor": 20 if args.quick else args.toy_steps}
    targets = {"tiny-lego": args.lego_target, "toyworld-indoor": args.toy_target}
    vanilla = vanilla_reference(args.quick)
    load_at_start = load_average()

    name = "nerf_ablation_quick" if args.quick else "nerf_ablation"
    tables: dict[str, dict] = {}
    earlier_rows: dict[str, list[dict]] = {}
    if args.keep_earlier and (RESULTS / f"{name}.json").is_file():
        earlier = json.loads((RESULTS / f"{name}.json").read_text())
        for scene, earlier_table in earlier["scenes"].items():
            kept = [{"command": earlier["command"], "load_average_start_end": earlier["load_average_start_end"],
                     **row} for row in earlier_table["rows"] if scene not in scene_names or row["name"] not in variants]
            earlier_rows[scene] = kept
            tables[scene] = {**earlier_table, "rows": kept}

    def table(scene_name: str, runs: dict[str, list[dict]], reused: bool) -> dict:
        rows = []
        for variant, variant_runs in runs.items():
            if not variant_runs:
                continue
            summary = summarise(variant_runs)
            source = "bench/results/nerf_speed.json" if variant == "fast" and reused else "this run"
            row = {"name": variant, "command": command_line(), "source": source,
                   "config": variant_config(variant, args.fixed_batch).to_dict(), "summary": summary,
                   "runs": variant_runs}
            if scene_name == "tiny-lego" and vanilla is not None:
                row["against_vanilla"] = against_vanilla(variant_runs, summary, vanilla)
            rows.append(row)
        rows += earlier_rows.get(scene_name, [])
        return {"steps": steps[scene_name], "target_psnr_db": targets[scene_name], "rows": rows}

    def write(complete: bool) -> Path:
        """The results so far (after every run, so that a run cut short still leaves its finished rows)."""
        return write_result(name, {
            "machine": machine(args.threads, allocator),
            "command": command_line(),
            "load_average_start_end": [load_at_start, load_average()],
            "complete": complete,
            "repeats": repeats,
            "seeds": [args.seed + r for r in range(repeats)],
            "eval_every": eval_every,
            "eval_views": eval_views,
            "fixed_batch_rays": args.fixed_batch,
            "vanilla_reference": vanilla,
            "quick": args.quick,
            "scenes": tables,
        })

    for scene_name in scene_names:
        if scene_name == "tiny-lego":
            scene = tiny_lego()
        else:
            scene = materialised(make_scene("indoor", n_train=100, n_test=10, width=80, height=60, seed=0))
        runs: dict[str, list[dict]] = {v: [] for v in variants}
        seeds = [args.seed + r for r in range(repeats)]
        reused = None
        if scene_name == "tiny-lego" and "fast" in variants and args.shipped_from_speed and not args.quick:
            reused = speed_runs(steps[scene_name], eval_every, eval_views, seeds)
            if reused is not None:
                runs["fast"] = reused
                print("tiny-lego: fast row taken from bench/results/nerf_speed.json", flush=True)
        for r in range(repeats):
            for variant in variants:
                if variant == "fast" and reused is not None:
                    continue
                config = variant_config(variant, args.fixed_batch)
                if scene_name == "tiny-lego":
                    config = config.replace(train=dataclasses.replace(config.train, near=LEGO_NEAR, far=LEGO_FAR))
                print(f"{scene_name}, repeat {r + 1}/{repeats}: {variant} for {steps[scene_name]} steps, seed "
                      f"{args.seed + r} ...", flush=True)
                run = dataclasses.asdict(timed_run(variant, scene, config, steps[scene_name], eval_views,
                                                   args.device, args.progress, seed=args.seed + r,
                                                   eval_every=eval_every, target_psnr_db=targets[scene_name]))
                print(f"  {run['train_seconds']} s, {run['train_rays_per_second']} train rays/s, "
                      f"{run['render_rays_per_second']} render rays/s, {run['samples_per_ray']} samples/ray, "
                      f"{run['psnr_db']} dB, target at {run['seconds_to_target']} s", flush=True)
                runs[variant].append(run)
                tables[scene_name] = table(scene_name, runs, reused is not None)
                write(complete=False)
        tables[scene_name] = table(scene_name, runs, reused is not None)
        rows = tables[scene_name]["rows"]
        print(f"\n{scene_name}: {steps[scene_name]} steps, target {targets[scene_name]} dB, {repeats} repeat(s)")
        print_table([summary_row(r["name"], r["summary"], repeats) for r in rows], TABLE_COLUMNS)
        if scene_name == "tiny-lego" and vanilla is not None:
            print_table([{"name": r["name"], **{k: v if not isinstance(v, dict) else v["mean"]
                                                for k, v in r["against_vanilla"].items()}} for r in rows],
                        ["name", "train_speedup_ratio", "render_speedup_ratio", "equal_time_seconds",
                         "vanilla_psnr_db", "psnr_db_at_equal_time"])
    print(f"-> {write(complete=True)}")


if __name__ == "__main__":
    main()
