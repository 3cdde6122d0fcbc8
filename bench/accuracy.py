"""The LENS paper's accuracy experiments at CPU scale (issue #5): does real + LENS beat real only?

    (a) toy world: CoordiNet on real only, then real + LENS at 100 %, 500 % and 1000 %
        (paper table 2, figure 5);
    (b) toy world, LENS at 500 % with and without density-volume pruning (table 3);
    (c) toy world oracle: the 1000 % LENS poses rendered by the exact toy-world renderer,
        which separates the pose distribution from the render quality (table 4);
    (d) ../shared/data/7scenes-redkitchen-subset: real only against real + LENS.

Every regressor gets the same step budget (epochs x steps per epoch x batch), so a run with
synthetic views sees no more images than the real-only one, only other ones. Fixed seeds.

Full run (about an hour and a half on the 2-core development machine; run it on a quiet machine):
    python -u bench/accuracy.py
Smoke run (a few minutes): python -u bench/accuracy.py --quick

Prints a table and writes bench/results/accuracy.json plus bench/results/accuracy_*.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from nerf_common import RESULTS, command_line, machine

from lens_core.datasets import Scene, load_scene
from lens_core.datasets.images import ImageArray
from lens_core.datasets.toyworld import ToyWorld, make_world
from lens_core.lens.plan import LensPlan, plan_virtual_views
from lens_core.lens.presets import lens_preset
from lens_core.lens.volume import DensityVolume, build_density_volume
from lens_core.metrics import PoseErrors
from lens_core.nerf.config import preset as nerf_preset
from lens_core.nerf.renderer import NerfRenderer, iter_pose_query, scene_sigma_fn
from lens_core.nerf.train import Trainer
from lens_core.plots import RatioErrors, plot_error_vs_ratio
from lens_core.regress.config import RegressConfig, regress_preset
from lens_core.regress.evaluate import plot_error_cdf
from lens_core.regress.train import train_regressor

SEVEN_SCENES = Path(__file__).resolve().parents[2] / "shared" / "data" / "7scenes-redkitchen-subset"


@dataclass(frozen=True)
class Row:
    """One trained regressor and its test errors."""

    experiment: str
    """"a", "b", "c" or "d" (the paper experiment it reproduces)."""
    name: str
    """What the regressor was trained on."""
    scene: str
    real_images: int
    synthetic_images: int
    ratio: float
    """Synthetic images per real training image."""
    resolution: str
    """Network input, height x width."""
    backbone: str
    epochs: int
    steps: int
    """Optimiser steps (the same for every row of a scene)."""
    median_translation_m: float
    median_rotation_deg: float
    train_seconds: float


@dataclass(frozen=True)
class NerfWorld:
    """A scene, its trained NeRF-W and what it took."""

    scene: Scene
    trainer: Trainer
    nerf_seconds: float
    nerf_steps: int
    test_psnr_db: float | None


def train_nerf(scene: Scene, steps: int, downscale: int, seed: int) -> NerfWorld:
    """The fast preset for a fixed number of steps (not a wall-time budget, so the result does not depend on
    what else the machine runs)."""
    base = nerf_preset("fast")
    config = base.replace(train=dataclasses.replace(base.train, iterations=steps, max_seconds=None, seed=seed,
                                                    downscale=downscale, checkpoint_every=0))
    trainer = Trainer(scene, config, progress=False, log=print)
    result = trainer.fit()
    print(f"  NeRF-W: {result.steps} steps in {result.seconds:.0f} s, {result.samples_per_ray:.1f} samples/ray, "
          f"held-out PSNR {result.eval.psnr_db if result.eval else float('nan'):.2f} dB", flush=True)
    trainer.model.eval()
    return NerfWorld(scene, trainer, result.seconds, result.steps,
                     None if result.eval is None else result.eval.psnr_db)


def density_volume(scene: Scene, sigma_fn, world_preset: str) -> DensityVolume:
    """The NeRF's density volume (LENS sec. 3.2), built once and shared by every ratio's plan."""
    started = time.perf_counter()
    train = scene.indices("train")
    volume = build_density_volume(sigma_fn, scene.camera_centres[train], lens_preset(world_preset).volume,
                                  scene.metric_scale)
    print(f"  density volume: grid {tuple(volume.grid.shape)}, {len(volume)} dense points "
          f"({time.perf_counter() - started:.0f} s)", flush=True)
    return volume


def plan(scene: Scene, volume: DensityVolume, world_preset: str, ratio: float, pruning: bool,
         seed: int) -> LensPlan:
    config = lens_preset(world_preset, views_per_image=ratio, density_pruning=pruning)
    return plan_virtual_views(scene, None, config, seed=seed, volume=volume)


def rendered_scene(query, images: np.ndarray, name: str) -> Scene:
    """Rendered views of a pose query as a Scene whose frames are all training frames."""
    return Scene(name=name, poses=query.poses, intrinsics=tuple(query.intrinsics), split=("train",) * len(query),
                 images=ImageArray(images), image_names=query.names, source_format="lens",
                 metric_scale=query.metric_scale)


def nerf_render(nerf: NerfWorld, plan_: LensPlan, size: tuple[int, int]) -> Scene:
    """Render the plan's views with the NeRF at (width, height)."""
    query = dataclasses.replace(plan_.query, intrinsics=tuple(k.resized(*size) for k in plan_.query.intrinsics))
    renderer = NerfRenderer(nerf.trainer.model, nerf.trainer.bounds, chunk=8192)
    started = time.perf_counter()
    with torch.no_grad():
        images = np.stack([view.rgb for _, view in iter_pose_query(renderer, query, progress=False)])
    print(f"  rendered {len(images)} NeRF views at {size[0]}x{size[1]} in {time.perf_counter() - started:.0f} s",
          flush=True)
    return rendered_scene(query, images, "lens")


def oracle_render(world: ToyWorld, plan_: LensPlan) -> Scene:
    """The same views from the exact toy-world renderer (table 4's oracle)."""
    query = plan_.query
    images = np.stack([world.render(pose, k).rgb for pose, k in zip(query.poses, query.intrinsics, strict=True)])
    return rendered_scene(query, images, "oracle")


def regress(experiment: str, name: str, real: Scene, synthetic: tuple[Scene, ...], config: RegressConfig,
            out: Path) -> tuple[Row, PoseErrors]:
    started = time.perf_counter()
    trained = train_regressor(real, synthetic, config, out / f"{experiment}_{name.replace(' ', '_')}", progress=False)
    errors = trained.test_errors
    n_real = len(real.indices("train"))
    n_synth = sum(len(s) for s in synthetic)
    row = Row(experiment=experiment, name=name, scene=real.name, real_images=n_real, synthetic_images=n_synth,
              ratio=round(n_synth / n_real, 3), resolution=f"{config.model.image_height}x{config.model.image_width}",
              backbone=config.model.backbone, epochs=config.train.epochs,
              steps=config.train.epochs * int(config.train.steps_per_epoch or 0),
              median_translation_m=round(errors.median_translation_m, 4),
              median_rotation_deg=round(errors.median_rotation_deg, 3),
              train_seconds=round(time.perf_counter() - started, 1))
    print(f"  ({experiment}) {name:<28} {n_real:>4} real + {n_synth:>5} synthetic: "
          f"{row.median_translation_m:.3f} m, {row.median_rotation_deg:.2f} deg ({row.train_seconds:.0f} s)",
          flush=True)
    return row, errors


def regress_config(args: argparse.Namespace) -> RegressConfig:
    return regress_preset("cpu").replace(
        model={"backbone": args.backbone},
        train={"epochs": args.epochs, "steps_per_epoch": args.steps_per_epoch, "seed": args.seed},
    )


def toy_world_experiments(args, config: RegressConfig, out: Path) -> tuple[list[Row], dict]:
    world = make_world(args.world, n_train=args.n_train, n_test=args.n_test, width=args.width, height=args.height,
                       seed=args.seed, test_heading=args.test_heading)
    scene = world.scene()
    print(f"toy world {args.world}: {args.n_train} train / {args.n_test} test frames at {args.width}x{args.height}")
    nerf = train_nerf(scene, args.nerf_steps, 1, args.seed)
    volume = density_volume(scene, scene_sigma_fn(nerf.trainer.model, nerf.trainer.bounds), args.world)
    size = (round(args.width * args.render_scale), round(args.height * args.render_scale))
    rows, curves, points = [], {}, []
    row, errors = regress("a", "real only", scene, (), config, out)
    rows.append(row)
    curves["real only"] = errors
    points.append(RatioErrors(0.0, errors, "real only"))
    plans = {}
    for ratio in args.ratios:
        plans[ratio] = plan(scene, volume, args.world, ratio, True, args.seed)
        synthetic = nerf_render(nerf, plans[ratio], size)
        name = f"real + LENS {ratio * 100:.0f}%"
        row, errors = regress("a", name, scene, (synthetic,), config, out)
        rows.append(row)
        curves[name] = errors
        points.append(RatioErrors(ratio, errors, name))
    ablation = plan(scene, volume, args.world, args.ablation_ratio, False, args.seed)
    row, _ = regress("b", f"real + LENS {args.ablation_ratio * 100:.0f}% no volume", scene,
                     (nerf_render(nerf, ablation, size),), config, out)
    rows.append(row)
    oracle_ratio = max(args.ratios)
    row, errors = regress("c", f"real + oracle {oracle_ratio * 100:.0f}%", scene,
                          (oracle_render(world, plans[oracle_ratio]),), config, out)
    rows.append(row)
    curves[row.name] = errors
    plot_error_vs_ratio(points, path=args.out.parent / "accuracy_toyworld_ratio.png",
                        title=f"toy world ({args.world}): CoordiNet error vs LENS ratio")
    plot_error_cdf(curves, path=args.out.parent / "accuracy_toyworld_cdf.png", title=f"toy world ({args.world})")
    nerf_info = {"preset": args.world, "train": args.n_train, "test": args.n_test, "test_heading": args.test_heading,
                 "resolution": f"{args.width}x{args.height}", "top_ratio": oracle_ratio,
                 "ablation_ratio": args.ablation_ratio, "nerf_steps": nerf.nerf_steps,
                 "nerf_seconds": round(nerf.nerf_seconds, 1), "nerf_test_psnr_db": nerf.test_psnr_db,
                 "virtual_cameras": {f"{r:g}": len(p.cameras) for r, p in plans.items()},
                 "dense_points": len(volume), "volume_grid": list(volume.grid.shape)}
    return rows, nerf_info


def seven_scenes_experiment(args, config: RegressConfig, out: Path) -> tuple[list[Row], dict]:
    if not SEVEN_SCENES.is_dir():
        raise SystemExit(f"{SEVEN_SCENES}: missing; the benchmark expects ../shared/data beside the repository")
    scene = load_scene(SEVEN_SCENES)
    print(f"7-Scenes subset: {len(scene.indices('train'))} train / {len(scene.indices('test'))} test frames")
    nerf = train_nerf(scene, args.seven_nerf_steps, args.seven_downscale, args.seed)
    volume = density_volume(scene, scene_sigma_fn(nerf.trainer.model, nerf.trainer.bounds), "indoor")
    lens_plan = plan(scene, volume, "indoor", args.seven_ratio, True, args.seed)
    size = (round(config.model.image_width * args.render_scale), round(config.model.image_height * args.render_scale))
    synthetic = nerf_render(nerf, lens_plan, size)
    rows, curves = [], {}
    for name, extra in (("real only", ()), (f"real + LENS {args.seven_ratio * 100:.0f}%", (synthetic,))):
        row, errors = regress("d", name, scene, extra, config, out)
        rows.append(row)
        curves[name] = errors
    plot_error_cdf(curves, path=args.out.parent / "accuracy_7scenes_cdf.png", title="7-Scenes redkitchen subset")
    info = {"steps": nerf.nerf_steps, "seconds": round(nerf.nerf_seconds, 1), "test_psnr_db": nerf.test_psnr_db,
            "downscale": args.seven_downscale, "virtual_cameras": len(lens_plan.cameras)}
    return rows, info


def print_table(rows: list[Row]) -> None:
    print(f"\n{'exp':<4}{'trained on':<32}{'real':>6}{'synth':>7}{'input':>8}{'steps':>7}{'t (m)':>9}{'R (deg)':>9}")
    for r in rows:
        print(f"{r.experiment:<4}{r.name:<32}{r.real_images:>6}{r.synthetic_images:>7}{r.resolution:>8}{r.steps:>7}"
              f"{r.median_translation_m:>9.3f}{r.median_rotation_deg:>9.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", default="indoor", choices=("indoor", "outdoor"))
    parser.add_argument("--test-heading", default="same", choices=("same", "different"),
                        help="toy-world test loop: the training loop's view direction (LENS's setting) or other ones")
    parser.add_argument("--n-train", type=int, default=60)
    parser.add_argument("--n-test", type=int, default=30)
    parser.add_argument("--width", type=int, default=80)
    parser.add_argument("--height", type=int, default=60)
    parser.add_argument("--nerf-steps", type=int, default=600)
    parser.add_argument("--render-scale", type=float, default=0.5,
                        help="render the LENS views at this fraction of the regressor's input size (the loader "
                             "resizes every image to the input; a CPU NeRF pays per ray)")
    parser.add_argument("--ratios", type=float, nargs="+", default=[1.0, 5.0, 10.0])
    parser.add_argument("--ablation-ratio", type=float, default=5.0)
    parser.add_argument("--backbone", default="mobilenet_v3_small")
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--steps-per-epoch", type=int, default=50)
    parser.add_argument("--seven-nerf-steps", type=int, default=600)
    parser.add_argument("--seven-downscale", type=int, default=4)
    parser.add_argument("--seven-ratio", type=float, default=1.0)
    parser.add_argument("--part", choices=("all", "toy", "seven"), default="all",
                        help="run one part only (two processes can run the parts side by side, one thread each); "
                             "accuracy.json is written once both parts' records exist")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks the script end to end in minutes")
    parser.add_argument("--out", type=Path, default=RESULTS / "accuracy.json")
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "lens_accuracy",
                        help="folder for the regressor checkpoints (large; not results)")
    args = parser.parse_args()
    if args.quick:
        args.n_train, args.n_test, args.nerf_steps, args.seven_nerf_steps = 12, 6, 20, 20
        args.ratios, args.ablation_ratio, args.epochs, args.steps_per_epoch = [1.0, 2.0], 1.0, 1, 2
        args.seven_ratio, args.seven_downscale = 0.2, 8
    torch.set_num_threads(args.threads)
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    config = regress_config(args)
    for part in ("toy", "seven") if args.part == "all" else (args.part,):
        started = time.perf_counter()
        run = toy_world_experiments if part == "toy" else seven_scenes_experiment
        rows, info = run(args, config, work)
        print_table(rows)
        record = {"command": command_line(), "machine": machine(args.threads, None),
                  "seconds": round(time.perf_counter() - started, 1), "info": info,
                  "rows": [dataclasses.asdict(r) for r in rows]}
        part_file(args.out, part).write_text(json.dumps(record, indent=2) + "\n")
    records = {p: part_file(args.out, p) for p in ("toy", "seven")}
    parts = {p: json.loads(path.read_text()) for p, path in records.items() if path.is_file()}
    if set(parts) == {"toy", "seven"}:
        result = summary(parts["toy"], parts["seven"])
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"\ntranslation error reduction at {result['top_ratio_name']}: "
              f"{100 * result['translation_error_reduction']:.1f}% "
              f"(oracle {100 * result['oracle_translation_error_reduction']:.1f}%); wrote {args.out}")


def part_file(out: Path, part: str) -> Path:
    """Where one part's record goes, beside accuracy.json (accuracy_toy.json, accuracy_seven.json)."""
    return out.with_name(f"{out.stem}_{part}.json")


def summary(toy: dict, seven: dict) -> dict:
    """accuracy.json from the two parts' records (they may come from two processes run side by side)."""
    rows = [Row(**r) for r in toy["rows"] + seven["rows"]]
    info = toy["info"]
    top, ablation = f"real + LENS {info['top_ratio'] * 100:.0f}%", f"real + LENS {info['ablation_ratio'] * 100:.0f}%"
    by_name = {r.name: r for r in rows if r.experiment in "abc"}
    real = by_name["real only"].median_translation_m
    seven_real, seven_lens = (r.median_translation_m for r in rows if r.experiment == "d")
    return {
        "machine": toy["machine"],
        "command": [toy["command"], seven["command"]],
        "seconds": round(toy["seconds"] + seven["seconds"], 1),
        "goal": "toy world: real + LENS 1000% cuts the median translation error by >= 40% against real only",
        "top_ratio_name": top,
        "translation_error_reduction": round(1 - by_name[top].median_translation_m / real, 4),
        "oracle_translation_error_reduction": round(1 - by_name[f"real + oracle {info['top_ratio'] * 100:.0f}%"]
                                                    .median_translation_m / real, 4),
        "volume_ablation": {"with_volume_m": by_name[ablation].median_translation_m,
                            "without_volume_m": by_name[f"{ablation} no volume"].median_translation_m},
        "seven_scenes_translation_error_reduction": round(1 - seven_lens / seven_real, 4),
        "toy_world": info,
        "seven_scenes": seven["info"],
        "rows": [dataclasses.asdict(r) for r in rows],
    }


if __name__ == "__main__":
    main()
