"""`lens demo` on a quiet machine and beside processes that load every core: the same steps, the same figures.

Budgets are steps, so a loaded machine should only take longer. This bench runs `lens demo --out OUT/quiet`,
then starts --load-processes busy processes (a pure-Python loop each, one core's worth of load) and runs
`lens demo --out OUT/loaded` beside them, with the same seed. It compares every stage's figures in report.json
(steps, held-out PSNR, dense points, views, median errors) and the sha256 of every checkpoint the run wrote
(`*.safetensors`): all must match exactly. Throughputs (`*_per_s`) and wall times differ, and are reported with
the load average after each run.
    .venv/bin/python bench/demo_under_load.py [--nerf-steps N] [--out /tmp/demo_under_load]
Writes bench/results/demo_under_load.json.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import torch
from nerf_common import busy_processes, command_line, load_average, machine, write_result

LENS = Path(sys.executable).parent / "lens"


def figures(report: list[dict]) -> dict[str, dict[str, float]]:
    """Each stage's figures that a seeded run must reproduce (throughputs excluded)."""
    return {s["name"]: {k: v for k, v in s["numbers"].items() if not k.endswith("_per_s")} for s in report}


def checkpoint_hashes(out: Path) -> dict[str, str]:
    """sha256 of every safetensors file under `out`, by path relative to it."""
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*.safetensors"))}


def run_demo(out: Path, nerf_steps: int | None) -> dict:
    """One `lens demo` run into `out` (emptied first): its wall time, load, figures and checkpoint hashes."""
    shutil.rmtree(out, ignore_errors=True)
    command = [str(LENS), "demo", "--out", str(out), "--no-progress"]
    if nerf_steps is not None:
        command += ["--nerf-steps", str(nerf_steps)]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    report = json.loads((out / "report.json").read_text())
    return {
        "wall_seconds": round(seconds, 1),
        "load_average_after": load_average(),
        "stage_seconds": {s["name"]: round(s["seconds"], 1) for s in report},
        "throughputs": {s["name"]: {k: v for k, v in s["numbers"].items() if k.endswith("_per_s")} for s in report},
        "figures": figures(report),
        "checkpoint_sha256": checkpoint_hashes(out),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("/tmp/demo_under_load"), help="Folder for both runs.")
    parser.add_argument("--load-processes", type=int, default=2, help="Busy processes beside the loaded run.")
    parser.add_argument("--nerf-steps", type=int, default=None, help="NeRF-W steps (default: the demo's).")
    args = parser.parse_args()
    quiet = run_demo(args.out / "quiet", args.nerf_steps)
    print(f"quiet:  {quiet['wall_seconds']:.0f} s, load {quiet['load_average_after']}", flush=True)
    with busy_processes(args.load_processes):
        loaded = run_demo(args.out / "loaded", args.nerf_steps)
    print(f"loaded: {loaded['wall_seconds']:.0f} s, load {loaded['load_average_after']}", flush=True)
    same_figures = quiet["figures"] == loaded["figures"]
    same_checkpoints = bool(quiet["checkpoint_sha256"]) and quiet["checkpoint_sha256"] == loaded["checkpoint_sha256"]
    payload = {
        "machine": machine(torch.get_num_threads(), None),
        "command": command_line(),
        "load_processes": args.load_processes,
        "quiet": quiet,
        "loaded": loaded,
        "slowdown": round(loaded["wall_seconds"] / quiet["wall_seconds"], 2),
        "same_figures": same_figures,
        "same_checkpoints": same_checkpoints,
        "meets_goal": same_figures and same_checkpoints,
    }
    print(f"{'stage':<10} {'figure':<28} {'quiet':>12} {'loaded':>12}")
    for stage, numbers in quiet["figures"].items():
        for key, value in numbers.items():
            print(f"{stage:<10} {key:<28} {value:>12g} {loaded['figures'].get(stage, {}).get(key, float('nan')):>12g}")
    print(f"checkpoints identical: {same_checkpoints} ({len(quiet['checkpoint_sha256'])} files); "
          f"slowdown {payload['slowdown']}x")
    print(f"-> {write_result('demo_under_load', payload)}")


if __name__ == "__main__":
    main()
