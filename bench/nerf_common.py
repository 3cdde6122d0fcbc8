"""Shared parts of the NeRF benchmarks: the machine line, scenes, jemalloc, timed runs, result files."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lens_core.datasets import Scene, load_scene
from lens_core.datasets.images import ImageArray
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


def load_average() -> list[float]:
    """The machine's 1, 5 and 15 minute load averages (other processes slow a run down)."""
    return [round(v, 2) for v in os.getloadavg()]


@contextmanager
def busy_processes(count: int) -> Iterator[None]:
    """`count` processes that each spin a pure-Python loop (one core's worth of load) while the block runs."""
    load = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield
    finally:
        for process in load:
            process.kill()
            process.wait()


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
    seed: int
    steps: int
    train_seconds: float
    """Training wall time: optimiser steps and occupancy-grid updates, never the held-out evaluations."""
    train_rays_per_second: float
    samples_per_ray: float
    """Field evaluations per training ray (coarse + fine; marched samples kept by the grid)."""
    render_rays: int
    render_seconds: float
    render_rays_per_second: float
    test_views: int
    psnr_db: float
    """Held-out PSNR (pooled squared error over the test views) after the budget."""
    view_psnr_db: list[float]
    occupied_fraction: float | None
    eval_every: int
    """Steps between held-out evaluations during training (0: only after the budget)."""
    history: list[dict[str, float]]
    """Held-out PSNR during training: {step, seconds (training time at that step), psnr_db}; the last entry
    is the budget's."""
    target_psnr_db: float | None
    seconds_to_target: float | None
    """Training seconds at the first evaluation whose PSNR reached target_psnr_db; None: never within the budget."""
    steps_to_target: int | None
    """Steps at that evaluation (the resolution is eval_every)."""


def timed_run(name: str, scene: Scene, config: NerfConfig, steps: int, eval_views: int,
              device: str, progress: bool, seed: int | None = None, eval_every: int = 0,
              target_psnr_db: float | None = None) -> TimedRun:
    """Train `config` for `steps` optimiser steps (the budget: a loaded machine takes longer, not fewer
    steps), timing them, then render `eval_views` test views and score them. With eval_every, the same views
    are scored every eval_every steps during training (outside the timed steps: Trainer.fit times only
    train_step), and the first evaluation at or above target_psnr_db gives the time to target."""
    train = dataclasses.replace(config.train, iterations=steps, max_seconds=None, checkpoint_every=0,
                                eval_every=eval_every, eval_views=eval_views,
                                seed=config.train.seed if seed is None else seed)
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
    final_psnr = round(psnr(float(np.mean(errors))), 3)
    history = [{"step": int(h["step"]), "seconds": round(h["seconds"], 2), "psnr_db": round(h["psnr_db"], 3),
                **({"occupied_fraction": round(h["occupied_fraction"], 4)} if "occupied_fraction" in h else {})}
               for h in trainer.history]
    history.append({"step": result.steps, "seconds": round(result.seconds, 2), "psnr_db": final_psnr,
                    **({} if grid is None else {"occupied_fraction": round(grid.occupied_fraction, 4)})})
    reached = None if target_psnr_db is None else first_reaching(history, target_psnr_db)
    return TimedRun(
        name=name, preset=config.preset, seed=train.seed, steps=result.steps, train_seconds=round(result.seconds, 2),
        train_rays_per_second=round(result.rays_per_second, 1), samples_per_ray=round(result.samples_per_ray, 2),
        render_rays=rays, render_seconds=round(render_seconds, 2),
        render_rays_per_second=round(rays / render_seconds, 1) if render_seconds else 0.0,
        test_views=len(frames), psnr_db=final_psnr, view_psnr_db=view_psnr,
        occupied_fraction=None if grid is None else round(grid.occupied_fraction, 4),
        eval_every=eval_every, history=history, target_psnr_db=target_psnr_db,
        seconds_to_target=None if reached is None else reached["seconds"],
        steps_to_target=None if reached is None else int(reached["step"]),
    )


def first_reaching(history: list[dict[str, float]], target_psnr_db: float) -> dict[str, float] | None:
    """The first evaluation of `history` at or above the target PSNR (None: none reached it)."""
    return next((h for h in history if h["psnr_db"] >= target_psnr_db), None)


def psnr_at_seconds(history: list[dict[str, float]], seconds: float) -> dict[str, float] | None:
    """The last evaluation of `history` done within `seconds` of training (None: none that early)."""
    within = [h for h in history if h["seconds"] <= seconds]
    return within[-1] if within else None


def spread(values: list[float | None], digits: int = 2) -> dict[str, float | int | None]:
    """Mean, min and max of the values that are not None, and how many there are."""
    known = [float(v) for v in values if v is not None]
    if not known:
        return {"mean": None, "min": None, "max": None, "n": 0}
    return {"mean": round(sum(known) / len(known), digits), "min": round(min(known), digits),
            "max": round(max(known), digits), "n": len(known)}


SUMMARY_FIELDS = ("train_rays_per_second", "render_rays_per_second", "samples_per_ray", "psnr_db", "train_seconds",
                  "seconds_to_target", "steps_to_target", "occupied_fraction")


def summarise(runs: list[dict]) -> dict[str, dict[str, float | int | None]]:
    """Per figure of SUMMARY_FIELDS: mean, min, max over the repeats (n: repeats where it is defined; for the
    time to target, the repeats that reached the target)."""
    return {field: spread([r[field] for r in runs], 4 if field == "occupied_fraction" else 2)
            for field in SUMMARY_FIELDS}


def summary_row(name: str, summary: dict[str, dict], repeats: int) -> dict[str, str]:
    """One printable row: mean [min, max] per figure; the time to target also says how many repeats reached it."""
    def cell(field: str) -> str:
        s = summary[field]
        if s["mean"] is None:
            return "-"
        text = f"{s['mean']:g} [{s['min']:g}, {s['max']:g}]" if s["n"] > 1 else f"{s['mean']:g}"
        return text + (f" ({s['n']}/{repeats})" if field in ("seconds_to_target", "steps_to_target") else "")
    return {"name": name, **{field: cell(field) for field in SUMMARY_FIELDS}}


def materialised(scene: Scene) -> Scene:
    """The scene with its images loaded once into memory (toy-world images are ray-cast on every load)."""
    return dataclasses.replace(scene, images=ImageArray(np.stack([scene.image(i) for i in range(len(scene))])))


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
