"""Toy-world render speed per view and resolution, plus preview grids of train / test views.

Run: .venv/bin/python bench/toyworld_speed.py
Writes bench/results/toyworld_speed.json (machine, command, rows, seconds_per_view_160x120)
and bench/results/toyworld_{outdoor,indoor}.png (top row: training views, bottom: test views).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from lens_core.cameras import Intrinsics
from lens_core.datasets.toyworld import ToyWorld, make_world

RESULTS = Path(__file__).resolve().parent / "results"
RESOLUTIONS = ((80, 60), (160, 120), (320, 240), (640, 480))
VIEWS = {80: 12, 160: 12, 320: 4, 640: 2}  # views timed per resolution


@dataclass(frozen=True)
class Row:
    """One measured configuration."""

    preset: str
    """World preset."""
    width: int
    """Image width, pixels."""
    height: int
    """Image height, pixels."""
    supersample: int
    """Rays per pixel along each axis."""
    views: int
    """Views timed (distinct poses along both paths)."""
    seconds_per_view: float
    """Median wall time of one render."""
    rays_per_second: float
    """Rays cast and shaded per second at the median time."""


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    model = ""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        lines = cpuinfo.read_text().splitlines()
        names = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
        model = names[0] if names else ""
    return f"{platform.platform()}; {model or cpu}; {os.cpu_count()} logical CPUs; numpy {np.__version__}"


def time_views(world: ToyWorld, width: int, height: int, supersample: int, views: int) -> Row:
    intrinsics = Intrinsics.from_fov(width, height, world.config.fov_x_deg)
    poses = np.concatenate([world.train_poses, world.test_poses])
    picks = poses[np.linspace(0, len(poses) - 1, views).astype(int)]
    world.render(picks[0], intrinsics, supersample)  # warm up
    times = []
    for pose in picks:
        start = time.perf_counter()
        world.render(pose, intrinsics, supersample)
        times.append(time.perf_counter() - start)
    seconds = float(np.median(times))
    rays = width * height * supersample**2
    return Row(world.config.preset, width, height, supersample, views, seconds, rays / seconds)


def preview(world: ToyWorld, path: Path) -> None:
    """A 2 x 4 grid at the configured resolution: training views on top, test views below."""
    rows = []
    for poses in (world.train_poses, world.test_poses):
        picks = poses[np.linspace(0, len(poses), 4, endpoint=False).astype(int)]
        rows.append(np.concatenate(list(world.render_images(picks, progress=False)), axis=1))
    grid = np.concatenate(rows, axis=0)
    Image.fromarray(np.round(grid * 255).astype(np.uint8)).save(path)


def main() -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    rows = []
    for preset in ("outdoor", "indoor"):
        world = make_world(preset)
        for width, height in RESOLUTIONS:
            rows.append(time_views(world, width, height, 1, VIEWS[width]))
        rows.append(time_views(world, 160, 120, 3, 4))
        preview(world, RESULTS / f"toyworld_{preset}.png")
    print(f"{'preset':8} {'resolution':>10} {'ss':>3} {'s/view':>9} {'rays/s':>11}")
    for r in rows:
        resolution = f"{r.width}x{r.height}"
        print(f"{r.preset:8} {resolution:>10} {r.supersample:>3} {r.seconds_per_view:9.4f} {r.rays_per_second:11,.0f}")
    headline = {
        p: next(r.seconds_per_view for r in rows if r.preset == p and r.width == 160 and r.supersample == 1)
        for p in ("outdoor", "indoor")
    }
    result = {
        "machine": machine(),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "rows": [asdict(r) for r in rows],
        "seconds_per_view_160x120": max(headline.values()),
        "seconds_per_view_160x120_outdoor": headline["outdoor"],
        "seconds_per_view_160x120_indoor": headline["indoor"],
    }
    (RESULTS / "toyworld_speed.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"seconds_per_view_160x120 (slower preset): {result['seconds_per_view_160x120']:.4f}")


if __name__ == "__main__":
    main()
