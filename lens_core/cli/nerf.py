"""`lens nerf`: train a NeRF-W on a scene, and render pose queries from a checkpoint."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import click
import numpy as np

from lens_core.nerf.config import PRESETS


@click.group()
def nerf() -> None:
    """Train NeRF-W models and render views from them."""


@nerf.command("train")
@click.argument("scene_path", metavar="SCENE", type=click.Path(exists=True, path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Checkpoint folder to write (checkpoint.json + model.safetensors).")
@click.option("--preset", type=click.Choice(PRESETS), default="fast", show_default=True,
              help="paper: nerf_pl PhotoTourism defaults; fast/cpu: small MLP + occupancy grid.")
@click.option("--iterations", type=int, default=None,
              help="Optimiser steps, the run's budget (the schedule follows them) [default: the preset's].")
@click.option("--minutes", type=float, default=None,
              help="Upper bound on training wall time: stop early if it is reached (a safety limit, not a budget).")
@click.option("--batch-rays", type=int, default=None, help="Rays per step [default: the preset's].")
@click.option("--near", type=float, default=None, help="Near bound, scene units [default: 1% of the scene size].")
@click.option("--far", type=float, default=None, help="Far bound, scene units [default: twice the scene size].")
@click.option("--downscale", type=int, default=None, help="Train on images shrunk by this integer factor.")
@click.option("--seed", type=int, default=None, help="Random seed [default: 0].")
@click.option("--checkpoint-every", type=int, default=None, help="Steps between checkpoints (0: only at the end).")
@click.option("--eval-every", type=int, default=None, help="Steps between held-out PSNR evaluations.")
@click.option("--lambda-depth", type=float, default=None,
              help="Weight of the depth term, for scenes with depth maps (7-Scenes) [default: 0, off].")
@click.option("--lambda-distortion", type=float, default=None,
              help="Weight of mip-NeRF 360's distortion loss [default: 0, off].")
@click.option("--bf16/--no-bf16", "bf16", default=None, help="bfloat16 autocast for the fields.")
@click.option("--resume", is_flag=True, help="Continue the run whose checkpoint is at --out.")
@click.option("--device", default=None, help="torch device [default: cuda when present, else cpu].")
@click.option("--format", "format_", default=None, help="Force a scene reader instead of detecting the format.")
@click.option("--progress/--no-progress", default=None, help="Progress bar [default: on a terminal].")
def train(scene_path: Path, out: Path, preset: str, iterations: int | None, minutes: float | None,
          batch_rays: int | None, near: float | None, far: float | None, downscale: int | None, seed: int | None,
          checkpoint_every: int | None, eval_every: int | None, lambda_depth: float | None,
          lambda_distortion: float | None, bf16: bool | None, resume: bool, device: str | None,
          format_: str | None, progress: bool | None) -> None:
    """Train a NeRF-W on the scene at SCENE and write its checkpoint to --out; prints a JSON summary."""
    from lens_core.datasets import SceneError, load_scene
    from lens_core.nerf.checkpoint import NerfCheckpointError
    from lens_core.nerf.config import preset as preset_config
    from lens_core.stage_functions import train_nerf_stage

    try:
        scene = load_scene(scene_path, format=format_)
    except SceneError as exc:
        raise click.ClickException(str(exc)) from None
    config = preset_config(preset)
    overrides = {"iterations": iterations, "batch_rays": batch_rays, "near": near, "far": far,
                 "downscale": downscale, "seed": seed, "checkpoint_every": checkpoint_every, "eval_every": eval_every,
                 "lambda_depth": lambda_depth, "lambda_distortion": lambda_distortion,
                 "max_seconds": None if minutes is None else 60.0 * minutes}
    try:
        train_config = dataclasses.replace(config.train, **{k: v for k, v in overrides.items() if v is not None})
        config = config.replace(train=train_config, autocast_bf16=config.autocast_bf16 if bf16 is None else bf16)
        staged = train_nerf_stage(scene, config, out, device=device, progress=progress, log=click.echo, resume=resume)
        result = staged.result
    except (ValueError, NerfCheckpointError) as exc:
        raise click.ClickException(str(exc)) from None
    summary = {
        "checkpoint": str(result.checkpoint), "steps": result.steps, "seconds": round(result.seconds, 2),
        "train_rays_per_second": round(result.rays_per_second, 1),
        "samples_per_ray": round(result.samples_per_ray, 2),
        "psnr_db": None if result.eval is None else round(result.eval.psnr_db, 3),
        "density_grid_seconds": round(staged.density_grid_seconds, 2),
    }
    click.echo(json.dumps(summary, indent=2))


@nerf.command("render")
@click.argument("checkpoint", type=click.Path(exists=True, path_type=Path))
@click.option("--poses", "poses_path", required=True, type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Pose-query JSON (lens-pose-query, as written by `lens poses`).")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Folder for the images (one PNG per frame, named as in the query).")
@click.option("--chunk", type=int, default=8192, show_default=True, help="Rays per forward pass (bounds memory).")
@click.option("--depth", "write_depth", is_flag=True,
              help="Also write NAME.depth.npy (z-depth, scene units) and NAME.acc.npy (opacity), float32.")
@click.option("--device", default=None, help="torch device [default: cuda when present, else cpu].")
@click.option("--scale-factor", type=float, default=1.0, show_default=True,
              help="nerf_pl .ckpt only: its scale_factor (scene units per NeRF unit).")
@click.option("--near", type=float, default=None, help="nerf_pl .ckpt only: near bound, NeRF units [0.1].")
@click.option("--far", type=float, default=None, help="nerf_pl .ckpt only: far bound, NeRF units [5].")
@click.option("--progress/--no-progress", default=None, help="Progress bar [default: on a terminal].")
def render(checkpoint: Path, poses_path: Path, out_dir: Path, chunk: int, write_depth: bool, device: str | None,
           scale_factor: float, near: float | None, far: float | None, progress: bool | None) -> None:
    """Render every frame of a pose query from CHECKPOINT (a LENS checkpoint folder or a nerf_pl .ckpt)."""
    import sys

    from PIL import Image

    from lens_core.lens.pose_query import PoseQuery, PoseQueryError
    from lens_core.nerf.checkpoint import NerfCheckpointError, load_checkpoint
    from lens_core.nerf.nerf_pl import DEFAULT_FAR, DEFAULT_NEAR, import_nerf_pl
    from lens_core.nerf.view_renderer import NerfRenderer, default_device, iter_pose_query

    device = device or str(default_device())
    try:
        query = PoseQuery.load(poses_path)
        if checkpoint.is_file() and checkpoint.suffix == ".ckpt":
            loaded = import_nerf_pl(checkpoint, scale_factor, DEFAULT_NEAR if near is None else near,
                                    DEFAULT_FAR if far is None else far, device=device)
        else:
            loaded = load_checkpoint(checkpoint, device=device)
        renderer = NerfRenderer(loaded.model, loaded.bounds, chunk=chunk, device=device)
        targets = [output_path(out_dir, name) for name in query.names]
        started = time.perf_counter()
        show = sys.stderr.isatty() if progress is None else progress
        for target, (_, view) in zip(targets, iter_pose_query(renderer, query, progress=show), strict=True):
            target.parent.mkdir(parents=True, exist_ok=True)
            Image.fromarray((np.clip(view.rgb, 0, 1) * 255 + 0.5).astype(np.uint8)).save(target)
            if write_depth:
                np.save(target.with_suffix(".depth.npy"), view.depth)
                np.save(target.with_suffix(".acc.npy"), view.accumulation)
    except (PoseQueryError, NerfCheckpointError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    seconds = time.perf_counter() - started
    pixels = sum(k.width * k.height for k in query.intrinsics)
    click.echo(json.dumps({"views": len(query), "out": str(out_dir), "seconds": round(seconds, 2),
                           "rays_per_second": round(pixels / seconds, 1) if seconds > 0 else None}, indent=2))


def output_path(out_dir: Path, name: str) -> Path:
    """out_dir / name, refusing names that would leave out_dir; a name without a suffix gets .png."""
    relative = Path(name)
    if relative.is_absolute() or ".." in relative.parts:
        raise ValueError(f"names: {name!r} must be a relative path inside the output folder")
    return out_dir / (relative if relative.suffix else relative.with_suffix(".png"))
