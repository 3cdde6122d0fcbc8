"""Short NeRF probes on the 7-Scenes subset: what limits held-out PSNR, fitting or generalising.

One run trains the `fast` preset, changed by any `--set section.field=value`, for `--steps` optimiser steps at
quarter size (160 x 120, as bench/nerf_quality.py), then scores 10 test and 10 training frames (evenly spread):
- test_psnr_db: static renders of the test frames with the nearest training camera's appearance (as
  nerf_quality), test_psnr_db_mean_appearance with the mean embedding (null without appearance);
- train_psnr_db: the same on training frames, so the gap between the two is what generalising costs;
- depth error: the median |rendered z - Kinect z| per frame, metres (geometry, whatever the colours);
- samples per ray and the grid's occupied fraction (empty space skipped).
`--include-test` also trains on the test frames (scored the same way): the PSNR that the model reaches on
those views when it has seen them, at the same budget.
Each run writes bench/results/seven_scenes_probe_rows/<name>.json; `--assemble` prints them all and writes
bench/results/seven_scenes_probe.json. Probes are one seed and short: they rank ideas, they prove nothing.
    .venv/bin/python bench/seven_scenes_probe.py --name base --steps 300
    .venv/bin/python bench/seven_scenes_probe.py --name seen --steps 300 --include-test
    .venv/bin/python bench/seven_scenes_probe.py --name static-depth --steps 300 --set field.appearance_dim=0 \\
        --set field.transient_dim=0 --set train.lambda_depth=10
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import torch
from nerf_common import RESULTS, command_line, load_average, machine, print_table, write_result
from nerf_quality import load_bench_scene

from lens_core.datasets import Scene
from lens_core.nerf.config import NerfConfig, preset
from lens_core.nerf.loss import psnr
from lens_core.nerf.train import Trainer
from lens_core.nerf.view_renderer import NerfRenderer

ROWS = RESULTS / "seven_scenes_probe_rows"
SCORED_FRAMES = 10


def with_overrides(config: NerfConfig, overrides: list[str]) -> NerfConfig:
    """Apply `section.field=value` overrides, each value parsed as the field's current type."""
    for item in overrides:
        key, _, text = item.partition("=")
        section_name, _, field = key.partition(".")
        section = getattr(config, section_name, None)
        if not text or section is None or not hasattr(section, field):
            raise SystemExit(f"--set {item!r}: expected section.field=value with a field of the NeRF config")
        kind = type(getattr(section, field))
        value = text.lower() in ("1", "true") if kind is bool else kind(text)
        config = config.replace(**{section_name: dataclasses.replace(section, **{field: value})})
    return config


def spread_frames(frames: np.ndarray) -> np.ndarray:
    return frames[np.linspace(0, len(frames) - 1, SCORED_FRAMES).round().astype(int)]


def score(scene: Scene, trainer: Trainer, renderer: NerfRenderer, frames: np.ndarray, mean_appearance: bool) -> dict:
    """Pooled PSNR, per-frame PSNR and per-frame median depth error of static renders of `frames`."""
    errors, depth_errors = [], []
    for i in frames:
        appearance = None if mean_appearance else trainer.evaluation_appearance(int(i))
        view = renderer.render_view(scene.poses[i], scene.intrinsics[i], appearance)
        errors.append(float(np.mean((view.rgb - scene.image(int(i))) ** 2)))
        measured = scene.depth(int(i))
        known = np.isfinite(measured)
        depth_errors.append(round(float(np.median(np.abs(view.depth[known] - measured[known]))), 3))
    return {"psnr_db": round(psnr(float(np.mean(errors))), 2),
            "view_psnr_db": [round(psnr(e), 2) for e in errors], "depth_error_m": depth_errors}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--name", help="Row name (the row file's name).")
    parser.add_argument("--steps", type=int, default=300, help="Optimiser steps (the budget).")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                        help="Change the fast preset, e.g. train.lambda_depth=10 (repeatable).")
    parser.add_argument("--include-test", action="store_true", help="Also train on the test frames.")
    parser.add_argument("--threads", type=int, default=1, help="torch threads.")
    parser.add_argument("--assemble", action="store_true", help="Only print the rows and write the JSON.")
    args = parser.parse_args()
    if not args.assemble:
        if not args.name:
            parser.error("--name: required for a run")
        torch.set_num_threads(args.threads)
        run(args)
    rows = [json.loads(p.read_text()) for p in sorted(ROWS.glob("*.json"))] if ROWS.is_dir() else []
    print_table(rows, ["name", "steps", "test_psnr_db", "train_psnr_db", "samples_per_ray", "occupied_fraction"])
    write_result("seven_scenes_probe", {"rows": rows})


def run(args: argparse.Namespace) -> None:
    scene = load_bench_scene("7scenes")
    config = with_overrides(preset("fast"), args.set)
    config = config.replace(train=dataclasses.replace(config.train, iterations=args.steps, max_seconds=None,
                                                      checkpoint_every=0, eval_every=0))
    fitted = dataclasses.replace(scene, split=tuple("train" for _ in scene.split)) if args.include_test else scene
    began = time.perf_counter()
    trainer = Trainer(fitted, config, device="cpu", progress=False)
    result = trainer.fit(final_eval=False)
    renderer = NerfRenderer(trainer.model, trainer.bounds, chunk=config.train.chunk_rays, device="cpu")
    test, train = spread_frames(scene.indices("test")), spread_frames(scene.indices("train"))
    on_test = score(scene, trainer, renderer, test, mean_appearance=False)
    on_train = score(scene, trainer, renderer, train, mean_appearance=False)
    with_mean = (score(scene, trainer, renderer, test, mean_appearance=True)
                 if trainer.model.embedding_appearance is not None else None)
    grid = trainer.model.occupancy
    row = {
        "name": args.name, "steps": result.steps, "overrides": args.set, "include_test": args.include_test,
        "train_seconds": round(result.seconds, 1), "seconds_with_scoring": round(time.perf_counter() - began, 1),
        "test_psnr_db": on_test["psnr_db"], "test_view_psnr_db": on_test["view_psnr_db"],
        "test_psnr_db_mean_appearance": None if with_mean is None else with_mean["psnr_db"],
        "train_psnr_db": on_train["psnr_db"], "train_view_psnr_db": on_train["view_psnr_db"],
        "test_depth_error_m": on_test["depth_error_m"], "train_depth_error_m": on_train["depth_error_m"],
        "samples_per_ray": round(result.samples_per_ray, 1),
        "occupied_fraction": None if grid is None else round(grid.occupied_fraction, 3),
        "machine": machine(args.threads, None), "command": command_line(), "load_average_after": load_average(),
    }
    ROWS.mkdir(parents=True, exist_ok=True)
    (ROWS / f"{args.name}.json").write_text(json.dumps(row, indent=2) + "\n")


if __name__ == "__main__":
    main()
