"""CPU render cost per view against rays per forward pass and glibc's heap thresholds, alone and beside a second
render process (two render workers on one machine).

It trains the small NeRF-W of `bench/farm_scaling.py`, then renders the same views in fresh processes (1 torch
thread each) for each variant, in one run:

- `8192 rays, glibc default`: the workers' setting before this benchmark;
- `1024 rays, glibc default`;
- `1024 rays, heap kept` (`lens_core.heap.keep_buffers_in_heap`): the workers' default now.

Each variant renders V views alone, then in two processes at once. It reports the median seconds per view, the
user and kernel CPU seconds, the peak resident memory, the speed-up against the first variant, and the pair's
slowdown against the same variant alone (1.0 = two processes cost each other nothing).

    .venv/bin/python bench/render_chunk.py              # 12 views of 64x48 each, about 6 minutes
    .venv/bin/python bench/render_chunk.py --views 4    # a quick check

Writes bench/results/render_chunk.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
RESULTS = REPO_ROOT / "bench" / "results" / "render_chunk.json"
WIDTH, HEIGHT = 64, 48


@dataclass(frozen=True)
class Variant:
    chunk_rays: int
    keep_heap: bool

    @property
    def label(self) -> str:
        return f"{self.chunk_rays} rays, {'heap kept' if self.keep_heap else 'glibc default'}"


VARIANTS = (Variant(8192, False), Variant(1024, False), Variant(1024, True))


@dataclass
class Measurement:
    """One render process."""

    seconds_per_view: float
    user_s: float
    system_s: float
    max_rss_mib: float


@dataclass
class Row:
    variant: str
    chunk_rays: int
    keep_heap: bool
    solo: Measurement
    pair: list[Measurement]
    speedup_vs_first: float
    pair_slowdown: float


def child(checkpoint: Path, variant: Variant, views: int, out: Path) -> None:
    """Render `views` views in this process and write its Measurement to `out`."""
    if variant.keep_heap:
        from lens_core.heap import keep_buffers_in_heap

        keep_buffers_in_heap()
    import torch
    from farm_scaling import toy_scene

    from lens_core.nerf.checkpoint import load_checkpoint
    from lens_core.nerf.view_renderer import NerfRenderer

    torch.set_num_threads(1)
    loaded = load_checkpoint(checkpoint, device="cpu")
    renderer = NerfRenderer(loaded.model, loaded.bounds, chunk=variant.chunk_rays, device="cpu")
    scene = toy_scene()
    intrinsics = scene.intrinsics[0].resized(WIDTH, HEIGHT)
    renderer.render_view(scene.poses[0], intrinsics)  # warm-up: first-call allocations and lazy init
    start = resource.getrusage(resource.RUSAGE_SELF)
    times = []
    for i in range(views):
        began = time.perf_counter()
        renderer.render_view(scene.poses[i % len(scene)], intrinsics)
        times.append(time.perf_counter() - began)
    end = resource.getrusage(resource.RUSAGE_SELF)
    out.write_text(json.dumps(asdict(Measurement(
        seconds_per_view=statistics.median(times), user_s=end.ru_utime - start.ru_utime,
        system_s=end.ru_stime - start.ru_stime, max_rss_mib=end.ru_maxrss / 1024))))


def spawn(checkpoint: Path, variant: Variant, views: int, out: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, __file__, "--child", str(checkpoint), str(variant.chunk_rays),
                             str(int(variant.keep_heap)), str(views), str(out)], env=env)


def measure(checkpoint: Path, variant: Variant, views: int, folder: Path, count: int) -> list[Measurement]:
    """`count` render processes at once; their measurements."""
    outs = [folder / f"{variant.chunk_rays}-{int(variant.keep_heap)}-{count}-{i}.json" for i in range(count)]
    processes = [spawn(checkpoint, variant, views, out) for out in outs]
    for process in processes:
        if process.wait() != 0:
            raise RuntimeError(f"render process for {variant.label} exited with {process.returncode}")
    return [Measurement(**json.loads(out.read_text())) for out in outs]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=12)
    parser.add_argument("--nerf-steps", type=int, default=40)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--child", nargs=5, metavar=("CHECKPOINT", "CHUNK", "HEAP", "VIEWS", "OUT"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        checkpoint, chunk, heap, views, out = args.child
        child(Path(checkpoint), Variant(int(chunk), heap == "1"), int(views), Path(out))
        return

    import torch
    from farm_scaling import toy_scene, train_checkpoint

    torch.set_num_threads(1)
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "torch": torch.__version__, "load_average_1m_before": round(os.getloadavg()[0], 2)}
    folder = Path(tempfile.mkdtemp(prefix="render-chunk-"))
    try:
        checkpoint = train_checkpoint(toy_scene(), folder / "checkpoint", args.nerf_steps)
        rows = []
        for variant in VARIANTS:
            solo = measure(checkpoint, variant, args.views, folder, 1)[0]
            pair = measure(checkpoint, variant, args.views, folder, 2)
            paired = statistics.mean(m.seconds_per_view for m in pair)
            first = rows[0].solo.seconds_per_view if rows else solo.seconds_per_view
            rows.append(Row(variant=variant.label, chunk_rays=variant.chunk_rays, keep_heap=variant.keep_heap,
                            solo=solo, pair=pair, speedup_vs_first=round(first / solo.seconds_per_view, 3),
                            pair_slowdown=round(paired / solo.seconds_per_view, 3)))
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    info["load_average_1m_after"] = round(os.getloadavg()[0], 2)
    result = {"machine": info, "command": " ".join(["python", "bench/render_chunk.py", *sys.argv[1:]]),
              "views": args.views, "resolution": f"{WIDTH}x{HEIGHT}", "rows": [asdict(row) for row in rows]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{'variant':<28} {'s/view':>7} {'user s':>7} {'sys s':>6} {'RSS MiB':>8} {'speed-up':>8} "
          f"{'pair s/view':>11} {'pair slowdown':>13}")
    for row in rows:
        paired = statistics.mean(m.seconds_per_view for m in row.pair)
        print(f"{row.variant:<28} {row.solo.seconds_per_view:>7.3f} {row.solo.user_s:>7.1f} "
              f"{row.solo.system_s:>6.1f} {row.solo.max_rss_mib:>8.0f} {row.speedup_vs_first:>8.2f} "
              f"{paired:>11.3f} {row.pair_slowdown:>13.3f}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
