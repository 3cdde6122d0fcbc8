"""Shared parts of the NeRF benchmarks: the machine line, scenes, jemalloc, timed runs, result files."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lens_core.datasets import Scene, load_scene
from lens_core.nerf.config import NerfConfig
from lens_core.nerf.loss import psnr
from lens_core.nerf.train import Trainer
from lens_core.nerf.view_renderer import NerfRenderer

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results"
TINY_LEGO = REPO.parent / "shared" / "data" / "tiny-lego" / "tiny_nerf_data.npz"
LEGO_NEAR, LEGO_FAR = 2.0, 6.0
"""The NeRF-synthetic bounds (scene units) used for lego by NeRF and nerf_pl."""
JEMALLOC_PATHS = ("/usr/lib/x86_64-linux-gnu/libjemalloc.so.2", "/usr/lib/aarch64-linux-gnu/libjemalloc.so.2")


def use_jemalloc(enabled: bool) -> str | None:
    """Re-execute this script with jemalloc preloaded (once); returns the library in use, if any."""
    current = os.environ.get("LD_PRELOAD", "")
    library = next((p for p in JEMALLOC_PATHS if Path(p).is_file()), None)
    if not enabled or library is None:
        return library if library and library in current else None
    if library not in current:
        os.environ["LD_PRELOAD"] = f"{library} {current}".strip()
        os.execv(sys.executable, [sys.executable, *sys.argv])
    return library


def machine(threads: int, allocator: str | None) -> str:
    names = []
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        names = [line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                 if line.startswith("model name")]
    device = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (f"{platform.platform()}; {names[0] if names else platform.machine()}; {os.cpu_count()} logical CPUs; "
            f"{device}; torch {torch.__version__} with {threads} threads; allocator "
            f"{'jemalloc (' + allocator + ')' if allocator else 'glibc malloc'}")


def command_line() -> str:
    return "python " + " ".join(shlex.quote(a) for a in [os.path.relpath(sys.argv[0], REPO), *sys.argv[1:]])


def tiny_lego() -> Scene:
    """../shared/data/tiny-lego (100 train, 6 test views of 100 x 100)."""
    if not TINY_LEGO.is_file():
        raise SystemExit(f"{TINY_LEGO}: missing; the benchmarks expect ../shared/data beside the repository")
    return load_scene(TINY_LEGO)


@dataclass
class TimedRun:
    """One configuration trained for a step budget (timed), then rendered on the held-out views."""

    name: str
    preset: str
    steps: int
    train_seconds: float
    train_rays_per_second: float
    samples_per_ray: float
    render_rays: int
    render_seconds: float
    render_rays_per_second: float
    test_views: int
    psnr_db: float
    view_psnr_db: list[float]
    occupied_fraction: float | None


def timed_run(name: str, scene: Scene, config: NerfConfig, steps: int, eval_views: int,
              device: str, progress: bool) -> TimedRun:
    """Train `config` for `steps` optimiser steps (the budget: a loaded machine takes longer, not fewer
    steps), timing them, then render `eval_views` test views and score them."""
    train = dataclasses.replace(config.train, iterations=steps, max_seconds=None, checkpoint_every=0,
                                eval_every=0, eval_views=eval_views)
    trainer = Trainer(scene, config.replace(train=train), device=device, progress=progress)
    result = trainer.fit(final_eval=False)
    frames = trainer.evaluation_frames()
    renderer = NerfRenderer(trainer.model, trainer.bounds, chunk=config.train.chunk_rays, device=device)
    errors, view_psnr, rays = [], [], 0
    began = time.perf_counter()
    for i in frames:
        view = renderer.render_view(scene.poses[i], scene.intrinsics[i], trainer.evaluation_appearance(int(i)))
        mse = float(np.mean((view.rgb - scene.image(int(i))) ** 2))
        errors.append(mse)
        view_psnr.append(round(psnr(mse), 3))
        rays += view.rgb.shape[0] * view.rgb.shape[1]
    render_seconds = time.perf_counter() - began
    grid = trainer.model.occupancy
    return TimedRun(
        name=name, preset=config.preset, steps=result.steps, train_seconds=round(result.seconds, 2),
        train_rays_per_second=round(result.rays_per_second, 1), samples_per_ray=round(result.samples_per_ray, 2),
        render_rays=rays, render_seconds=round(render_seconds, 2),
        render_rays_per_second=round(rays / render_seconds, 1) if render_seconds else 0.0,
        test_views=len(frames), psnr_db=round(psnr(float(np.mean(errors))), 3), view_psnr_db=view_psnr,
        occupied_fraction=None if grid is None else round(grid.occupied_fraction, 4),
    )


def write_result(name: str, payload: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(payload, indent=2) + "\n")
    return path


def print_table(rows: list[dict], columns: list[str]) -> None:
    widths = [max(len(c), *(len(str(r[c])) for r in rows)) for c in columns]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)))
    for row in rows:
        print("  ".join(str(row[c]).ljust(w) for c, w in zip(columns, widths, strict=True)))
