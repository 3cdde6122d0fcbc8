"""Per-image localize latency: the exported ONNX model under ONNX Runtime on one core, beside torch eager on one
thread, on the same real 7-Scenes frames.

The model is the CPU preset's CoordiNet (EfficientNet-b0, 60x80 input), trained for `--train-steps` steps on the
indoor toy world (latency does not depend on how well it is trained) and exported by `lens_core.regress.export`;
or `--checkpoint` names a trained one. Inputs are the 40 test frames of ../shared/data/7scenes-redkitchen-subset
(640x480), resized to the input size beforehand with training's resize, so the model rows time the network alone;
the `+ resize` row adds the torch-free resize of the full frame (lens_core.localizer.resize_image).

One image per call, `--iterations` timed calls per runtime after `--warmup`, the runtimes alternating in rounds
of 20 calls so that a change of machine load hits both; each call's wall time (the figures the goals are about)
and its CPU time (time.process_time: what it needs of one core, which a busy machine does not inflate much):
- onnxruntime: `OnnxLocalizer(path, threads=1)` (intra_op_num_threads = inter_op_num_threads = 1);
- torch eager: `torch.set_num_threads(1)`, the same graph (`LocalizerModule`) under `torch.inference_mode()`.

The HTTP part (the route through a real uvicorn with 1 and 8 clients) is bench/localize_http.py, which writes
the `http` section of the same file; this script keeps that section and copies its headline p99s.

Prints a table and writes bench/results/localize_latency.json (machine, command, rows; headline figures at top
level, with the goals: ONNX Runtime p99 < 10 ms on one core, >= 2x faster than torch eager).

    .venv/bin/python bench/localize_latency.py --iterations 300
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
KITCHEN = SHARED_DATA / "7scenes-redkitchen-subset"
RESULTS = REPO_ROOT / "bench" / "results" / "localize_latency.json"
GOAL_ONNX_P99_MS = 10.0
GOAL_SPEEDUP = 2.0
GOAL_HTTP_P99_MS = 50.0
ROUND = 20
"""Calls per runtime before switching to the other one."""


@dataclass
class Row:
    what: str
    runtime: str
    threads: int
    images: int
    cpu_p50_ms: float
    """CPU time of the process per call (time.process_time): what the call needs of a core, whatever the load."""
    cpu_p99_ms: float
    p50_ms: float
    p90_ms: float
    p99_ms: float
    mean_ms: float
    max_ms: float


def percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank percentile: the smallest value with at least q% of the values at or below it."""
    rank = max(1, -(-len(sorted_values) * q // 100))  # ceil(n q / 100)
    return sorted_values[int(rank) - 1]


def row(what: str, runtime: str, threads: int, seconds: list[float], cpu_seconds: list[float]) -> Row:
    ms = sorted(s * 1e3 for s in seconds)
    cpu_ms = sorted(s * 1e3 for s in cpu_seconds)
    return Row(what, runtime, threads, len(ms), round(percentile(cpu_ms, 50), 3), round(percentile(cpu_ms, 99), 3),
               round(percentile(ms, 50), 3), round(percentile(ms, 90), 3), round(percentile(ms, 99), 3),
               round(float(np.mean(ms)), 3), round(ms[-1], 3))


# ---------------------------------------------------------------------------------------------------------------
# The model and the frames


def train_checkpoint(folder: Path, steps: int) -> Path:
    """The CPU preset's CoordiNet trained for `steps` steps of 8 toy-world images (no augmentation)."""
    from lens_core.datasets.toyworld import make_scene
    from lens_core.regress import AugmentConfig, regress_preset, train_regressor

    config = regress_preset("cpu")
    height, width = config.model.image_size
    config = config.replace(train={"epochs": 1, "steps_per_epoch": steps, "batch_size": 8, "batchnorm_images": 32,
                                   "augment": AugmentConfig(0, 0, 0, 0)})
    scene = make_scene("indoor", n_train=16, n_test=4, width=width, height=height)
    return train_regressor(scene, [], config, folder, progress=False).folder


def kitchen_frames() -> list[Path]:
    paths = sorted((KITCHEN / "seq-02").glob("*.color.png"))
    if not paths:
        sys.exit(f"error: no 7-Scenes frames under {KITCHEN / 'seq-02'} (../shared/data is needed)")
    return paths


# ---------------------------------------------------------------------------------------------------------------
# Part 1: ONNX Runtime on one core beside torch eager on one thread


def model_latency(onnx_path: Path, checkpoint: Path, frames: list[Path], iterations: int, warmup: int) -> list[Row]:
    import torch

    from lens_core.localizer import OnnxLocalizer, read_image, resize_image
    from lens_core.regress.export import TorchLocalizer

    torch.set_num_threads(1)
    torch_runner = TorchLocalizer.from_checkpoint(checkpoint)
    onnx_runner = OnnxLocalizer(onnx_path, threads=1)
    images = [read_image(path) for path in frames]  # (480, 640, 3) each
    inputs = [torch_runner.prepare(image)[None] for image in images]  # (1, 3, 60, 80) each, training's resize
    for i in range(warmup):
        onnx_runner.run(inputs[i % len(inputs)])
        torch_runner.run(inputs[i % len(inputs)])
    times: dict[str, list[float]] = {"onnx": [], "torch": [], "onnx_resize": []}
    cpu_times: dict[str, list[float]] = {name: [] for name in times}
    calls = {
        "onnx": lambda i: onnx_runner.run(inputs[i]),
        "torch": lambda i: torch_runner.run(inputs[i]),
        "onnx_resize": lambda i: onnx_runner.run(resize_image(images[i], onnx_runner.input_size)[None]),
    }
    done = 0
    while done < iterations:
        count = min(ROUND, iterations - done)
        for name, call in calls.items():
            for k in range(done, done + count):
                start, cpu_start = time.perf_counter(), time.process_time()
                call(k % len(inputs))
                times[name].append(time.perf_counter() - start)
                cpu_times[name].append(time.process_time() - cpu_start)
        done += count
    size = f"{onnx_runner.input_size[1]}x{onnx_runner.input_size[0]}"
    return [
        row(f"network at {size}", "onnxruntime", 1, times["onnx"], cpu_times["onnx"]),
        row(f"network at {size}", "torch eager", 1, times["torch"], cpu_times["torch"]),
        row(f"resize from 640x480 (PIL) + network at {size}", "onnxruntime", 1, times["onnx_resize"],
            cpu_times["onnx_resize"]),
    ]


# ---------------------------------------------------------------------------------------------------------------


def machine(load_before: float) -> dict:
    import onnxruntime
    import torch

    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "onnxruntime": onnxruntime.__version__,
        "load_average_1m_before": round(load_before, 2),
        "load_average_1m_after": round(os.getloadavg()[0], 2),
        "note": "a 2-core machine shared with other work; the load averages say how busy it was (a load above 2 "
                "means every timed call waited for a core part of the time)",
    }


def print_table(rows: list[Row]) -> None:
    print(f"{'runtime':12} {'threads':>7} {'n':>5} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} {'max ms':>8} "
          f"{'cpu p50':>8} {'cpu p99':>8}  what")
    for r in rows:
        print(f"{r.runtime:12} {r.threads:7d} {r.images:5d} {r.p50_ms:8.2f} {r.p90_ms:8.2f} {r.p99_ms:8.2f} "
              f"{r.max_ms:8.2f} {r.cpu_p50_ms:8.2f} {r.cpu_p99_ms:8.2f}  {r.what}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=None, help="A trained CoordiNet checkpoint folder "
                        "[default: the CPU preset trained for --train-steps steps on the toy world].")
    parser.add_argument("--train-steps", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=300, help="Timed calls per runtime.")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    frames = kitchen_frames()

    from lens_core.localizer import OnnxLocalizer
    from lens_core.regress.export import export_onnx

    with tempfile.TemporaryDirectory(prefix="localize-model-") as tmp:
        checkpoint = args.checkpoint or train_checkpoint(Path(tmp) / "checkpoint", args.train_steps)
        start = time.perf_counter()
        onnx_path = export_onnx(checkpoint, Path(tmp) / "regressor.onnx")
        export_seconds = time.perf_counter() - start
        input_size = OnnxLocalizer(onnx_path).input_size
        rows = model_latency(onnx_path, checkpoint, frames, args.iterations, args.warmup)
        model_bytes = onnx_path.stat().st_size
    print_table(rows)

    onnx_row, torch_row = rows[0], rows[1]
    previous = json.loads(args.out.read_text()) if args.out.is_file() else {}
    http = previous.get("http")  # bench/localize_http.py's section, kept as it is
    speedup_p50 = torch_row.p50_ms / onnx_row.p50_ms
    speedup_p99 = torch_row.p99_ms / onnx_row.p99_ms
    result = {
        "machine": machine(load_before),
        "command": "python " + " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
        "model": {"preset": "cpu", "input_size": list(input_size), "onnx_bytes": model_bytes,
                  "export_seconds": round(export_seconds, 2),
                  "checkpoint": str(args.checkpoint) if args.checkpoint else f"cpu preset, {args.train_steps} steps"},
        "rows": [asdict(r) for r in rows],
        "onnx_p50_ms": onnx_row.p50_ms,
        "onnx_p99_ms": onnx_row.p99_ms,
        "torch_p50_ms": torch_row.p50_ms,
        "torch_p99_ms": torch_row.p99_ms,
        "speedup_p50": round(speedup_p50, 2),
        "speedup_p99": round(speedup_p99, 2),
        "onnx_cpu_p50_ms": onnx_row.cpu_p50_ms,
        "onnx_cpu_p99_ms": onnx_row.cpu_p99_ms,
        "torch_cpu_p50_ms": torch_row.cpu_p50_ms,
        "speedup_cpu_p50": round(torch_row.cpu_p50_ms / onnx_row.cpu_p50_ms, 2),
        "http_p99_ms_1_client": None if http is None else http.get("p99_ms_1_client"),
        "http_p99_ms_8_clients": None if http is None else http.get("p99_ms_8_clients"),
        "goals": {"onnx_p99_ms_below": GOAL_ONNX_P99_MS, "speedup_at_least": GOAL_SPEEDUP,
                  "http_p99_ms_8_clients_below": GOAL_HTTP_P99_MS},
        "goals_met": {
            "onnx_p99": onnx_row.p99_ms < GOAL_ONNX_P99_MS,
            "speedup": speedup_p50 >= GOAL_SPEEDUP,
            "http_p99_8_clients": None if http is None else http.get("goal_met"),
        },
    }
    if http is not None:
        result["http"] = http
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"onnxruntime p99 {onnx_row.p99_ms:.2f} ms (goal < {GOAL_ONNX_P99_MS}), torch eager p99 "
          f"{torch_row.p99_ms:.2f} ms: {speedup_p50:.2f}x at p50, {speedup_p99:.2f}x at p99 (goal >= {GOAL_SPEEDUP}x)")
    if http is not None:
        print(f"HTTP p99 with 8 clients {http.get('p99_ms_8_clients')} ms (bench/localize_http.py, kept; goal < "
              f"{GOAL_HTTP_P99_MS})")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
