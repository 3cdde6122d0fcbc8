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
- 7scenes: ../shared/data/7scenes-redkitchen-subset (144 train / 40 test frames of one redkitchen
  trajectory, test blocks 20 frames from any training frame), trained and scored at quarter size
  (160 x 120) for `--seven-steps`; every test frame is scored.
`--variants nerf-w,nerf-a` adds the same model without the transient head (NeRF-A); `--variants
nerf-w-depth` trains NeRF-W with the 7-Scenes Kinect depth term (train.lambda_depth = 1, scenes with
depth maps only); `nerf-depth` is a static NeRF (no appearance embedding, no transient head) with
lambda_depth = 10, chosen after one-seed 300-step probes on 7-Scenes (bench/seven_scenes_probe.py),
so it is reported beside the shipped preset, never instead of it.
Each row reports the grid's occupied fraction and the marched samples per ray. Beside the 7-Scenes goal the JSON
carries the nearest-ray oracle of bench/seven_scenes_diagnosis.py on the same test frames (the test frame's own
Kinect depth, the training frames' colours), the ceiling that the goal is measured against.

Each row is written to bench/results/nerf_quality_rows/<scene>-<variant>.json as it finishes, and
nerf_quality.json is assembled from every row file there, so rows can run in separate processes (one
per core) and a later run replaces only its own rows; `--assemble` only rebuilds the JSON.
Full run (about 2 x 15 min on a quiet machine, plus 7-Scenes):
    .venv/bin/python bench/nerf_quality.py --steps 1800
Quick check (50 steps per scene):
    .venv/bin/python bench/nerf_quality.py --quick
Writes bench/results/nerf_quality.json (or nerf_quality_quick.json with --quick).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os

import torch
from nerf_common import (
    LEGO_FAR,
    LEGO_NEAR,
    REPO,
    RESULTS,
    command_line,
    load_average,
    machine,
    print_table,
    spread,
    timed_run,
    tiny_lego,
    use_jemalloc,
    write_result,
)

from lens_core.datasets import Scene, load_scene
from lens_core.datasets.toyworld import make_scene
from lens_core.nerf.config import NerfConfig, preset

GOAL_LEGO_DB = 22.0
GOAL_SEVEN_DB = 20.0
SCENES = ("tiny-lego", "toyworld-outdoor", "7scenes")
VARIANTS = ("nerf-w", "nerf-a", "nerf-w-depth", "nerf-depth")
SEVEN = REPO.parent / "shared" / "data" / "7scenes-redkitchen-subset"
SEVEN_DOWNSCALE = 4
"""7-Scenes is read, trained and scored at quarter size, 160 x 120 (as in bench/accuracy.py); its depth maps
shrink with the images."""


def scene_config(scene_name: str, variant: str) -> NerfConfig:
    config = preset("fast")
    if variant == "nerf-a":
        config = config.replace(field=dataclasses.replace(config.field, transient_dim=0))
    if variant == "nerf-w-depth":
        config = config.replace(train=dataclasses.replace(config.train, lambda_depth=1.0))
    if variant == "nerf-depth":
        config = config.replace(field=dataclasses.replace(config.field, appearance_dim=0, transient_dim=0),
                                train=dataclasses.replace(config.train, lambda_depth=10.0))
    if scene_name == "tiny-lego":
        config = config.replace(train=dataclasses.replace(config.train, near=LEGO_NEAR, far=LEGO_FAR))
    return config


def load_bench_scene(name: str) -> Scene:
    if name == "tiny-lego":
        return tiny_lego()
    if name == "toyworld-outdoor":
        return make_scene("outdoor", n_train=100, n_test=10, width=80, height=60, seed=0)
    if not SEVEN.is_dir():
        raise SystemExit(f"{SEVEN}: missing; the benchmarks expect ../shared/data beside the repository")
    return load_scene(SEVEN).downscaled(SEVEN_DOWNSCALE)


def over_seeds(rows: list[dict]) -> dict[str, dict]:
    """Per scene/variant run with more than one seed: the seeds and the mean [min, max] of each figure."""
    groups: dict[str, list[dict]] = {}
    for row in rows:
        groups.setdefault(row["name"], []).append(row)
    return {name: {"seeds": sorted(r.get("seed", 0) for r in runs),
                   **{k: spread([r[k] for r in runs], 4 if k == "occupied_fraction" else 2)
                      for k in ("psnr_db", "samples_per_ray", "occupied_fraction", "train_seconds")}}
            for name, runs in groups.items() if len(runs) > 1}


def nearest_ray_oracle() -> dict | None:
    """The 7-Scenes ceiling that bench/seven_scenes_diagnosis.py measured on the same 10 test frames (perfect
    geometry, the training frames' colours), beside the goal; None until that bench has run."""
    path = RESULTS / "seven_scenes_diagnosis.json"
    if not path.is_file():
        return None
    oracle = json.loads(path.read_text()).get("nearest_ray_oracle_quarter_size")
    return None if oracle is None else {k: v for k, v in oracle.items() if k != "test_frames"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1800, help="Optimiser steps per scene (the budget).")
    parser.add_argument("--seven-steps", type=int, default=1200, help="Optimiser steps on 7-Scenes (the budget).")
    parser.add_argument("--eval-every", type=int, default=0,
                        help="Also score the test views every this many steps (PSNR at fixed steps; 0: at the end).")
    parser.add_argument("--seven-eval-views", type=int, default=40, help="7-Scenes test frames scored (all: 40).")
    parser.add_argument("--assemble", action="store_true", help="Only rebuild nerf_quality.json from the row files.")
    parser.add_argument("--scenes", default=",".join(SCENES), help=f"Comma list of {', '.join(SCENES)}.")
    parser.add_argument("--quick", action="store_true", help="50 steps per scene, one test view.")
    parser.add_argument("--variants", default="nerf-w",
                        help="Comma list of nerf-w (NeRF-W), nerf-a (no transient), nerf-w-depth and nerf-depth "
                             "(7-Scenes only).")
    parser.add_argument("--seed", type=int, default=0,
                        help="Training seed; rows of seeds other than 0 are written as <scene>-<variant>-seed<N>.json "
                             "and summarised per variant, the headline figures stay seed 0's.")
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
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        parser.error(f"--variants: unknown {unknown}")
    scene_names = [v.strip() for v in args.scenes.split(",") if v.strip()]
    if sorted(set(scene_names) - set(SCENES)):
        parser.error(f"--scenes: unknown {sorted(set(scene_names) - set(SCENES))}")

    rows_folder = RESULTS / ("nerf_quality_quick_rows" if args.quick else "nerf_quality_rows")
    for scene_name in [] if args.assemble else scene_names:
        scene = load_bench_scene(scene_name)
        budget = (20 if args.quick else args.seven_steps) if scene_name == "7scenes" else steps
        for variant in variants:
            if variant in ("nerf-w-depth", "nerf-depth") and scene.depths is None:
                continue
            print(f"training {variant} on {scene_name} for {budget} steps ...", flush=True)
            views = 1 if args.quick else len(scene.indices("test"))
            if scene_name == "7scenes" and not args.quick:
                views = min(views, args.seven_eval_views)
            run = timed_run(f"{scene_name}/{variant}", scene, scene_config(scene_name, variant), budget, views,
                            args.device, args.progress, seed=args.seed, eval_every=args.eval_every)
            row = {"scene": scene_name, "variant": variant, **dataclasses.asdict(run),
                   "machine": machine(args.threads, allocator), "command": command_line(),
                   "load_average_after": load_average()}
            rows_folder.mkdir(parents=True, exist_ok=True)
            suffix = f"-seed{args.seed}" if args.seed else ""
            (rows_folder / f"{scene_name}-{variant}{suffix}.json").write_text(json.dumps(row, indent=2) + "\n")
    rows = [json.loads(p.read_text()) for p in sorted(rows_folder.glob("*.json"))] if rows_folder.is_dir() else []
    if not rows:
        raise SystemExit(f"{rows_folder}: no rows yet")
    print_table([{"seed": 0, **r} for r in rows], ["scene", "variant", "seed", "steps", "train_rays_per_second",
                                                    "samples_per_ray", "occupied_fraction", "psnr_db"])
    seeded = [r for r in rows if r.get("seed", 0) != 0]
    rows = [r for r in rows if r.get("seed", 0) == 0]
    lego = next((r for r in rows if r["scene"] == "tiny-lego"), None)
    toy = next((r for r in rows if r["scene"] == "toyworld-outdoor"), None)
    seven = next((r for r in rows if r["scene"] == "7scenes" and r["variant"] == "nerf-w"), None)
    payload = {
        "machine": sorted({r.get("machine", machine(args.threads, allocator)) for r in rows}),
        "command": sorted({r["command"] for r in rows}),
        "notes": {r["name"]: r["note"] for r in rows if "note" in r},
        "steps_per_scene": steps,
        "seven_scenes_steps": None if seven is None else seven["steps"],
        "psnr_db": None if lego is None else lego["psnr_db"],
        "psnr_db_toyworld": None if toy is None else toy["psnr_db"],
        "psnr_db_seven_scenes": None if seven is None else seven["psnr_db"],
        "seven_scenes_variants": {r["variant"]: {k: r.get(k) for k in ("steps", "psnr_db", "samples_per_ray",
                                                                       "occupied_fraction", "train_seconds")}
                                  for r in rows if r["scene"] == "7scenes"},
        "goal_psnr_db": GOAL_LEGO_DB,
        "goal_psnr_db_seven_scenes": GOAL_SEVEN_DB,
        "meets_goal": None if lego is None else bool(lego["psnr_db"] >= GOAL_LEGO_DB),
        "meets_goal_seven_scenes": None if seven is None else bool(seven["psnr_db"] >= GOAL_SEVEN_DB),
        "seven_scenes_nearest_ray_oracle": nearest_ray_oracle(),
        "quick": args.quick,
        "over_seeds": over_seeds(rows + seeded),
        "rows": rows,
        "rows_other_seeds": seeded,
    }
    path = write_result("nerf_quality_quick" if args.quick else "nerf_quality", payload)
    for row in rows:
        print(f"{row['name']}: {row['psnr_db']:.2f} dB after {row['steps']} steps")
    print(f"(goals: tiny-lego {GOAL_LEGO_DB} dB, 7-Scenes {GOAL_SEVEN_DB} dB) -> {path}")


if __name__ == "__main__":
    main()
