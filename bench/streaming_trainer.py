"""Streaming trainer against batch mode: the same farm pipeline job, same steps, with `regressor.mode` "batch"
(CoordiNet trains once the last view is rendered) and "streaming" (the trainer starts beside the render stage and
takes each render chunk once it is finalised; the last quarter of its steps waits for the complete dataset).

A farm of real processes (tests/farm_harness.py: uvicorn, Redis, a SQLite job store, a local object store) with one
gpu worker, one cpu worker and one trainer, each torch process on 1 thread: on this 2-core machine the renderer and
the trainer stand for two devices, as on a farm. A toy world is uploaded once; each seed runs the pipeline in both
modes (in alternating order, so a drift of the machine's load touches both), the regressor seed being the seed.

Per job, from the API's job document and metrics.json's timeline (seconds from the job's start):
- `first_regressor_s`: the first usable regressor checkpoint (an epoch's weights, config and normalisation) stored;
- `last_view_s`: the last render chunk finalised;
- `total_s`: the job succeeded;
and the final median translation error on the toy world's test split.

Summary: the reduction of the total, 1 - streaming / batch, per seed and as mean with its min..max (goal: at least
25 %), beside the most streaming could save on that job (the batch job's overlap: min(render, (1 - final_share) x
train) / total), the time to the first regressor in both modes, and whether streaming's final error lies inside
batch's seed spread (min..max). The job's shape (views, steps) sets how much can overlap; it is in the JSON.
Writes bench/results/streaming_trainer.json.

    .venv/bin/python bench/streaming_trainer.py --short          # one seed, a smaller job (a few minutes)
    .venv/bin/python bench/streaming_trainer.py --seeds 0 1 2    # the full run
    .venv/bin/python bench/streaming_trainer.py --resummarise    # the summary again from the stored rows
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT / "tests"))

from farm_harness import CPU_WORKER, TRAINER, Farm, FarmOptions, gpu_workers, scene_archive  # noqa: E402

RESULTS = REPO_ROOT / "bench" / "results" / "streaming_trainer.json"
GOAL_REDUCTION = 0.25
MODES = ("batch", "streaming")
FINAL_SHARE = 0.25
"""The regressor spec's default final_share (`--final-share` runs another, reported beside the default)."""
ONE_THREAD = {"LENS_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass
class Row:
    mode: str
    seed: int
    total_s: float
    first_regressor_s: float
    last_view_s: float
    render_s: float
    train_s: float
    median_translation_m: float
    steps: int
    synthetic_frames: int


@dataclass(frozen=True)
class JobShape:
    nerf_steps: int
    views: int
    width: int
    height: int
    chunk_size: int
    epochs: int
    batch_size: int
    train_frames: int
    test_frames: int


FULL = JobShape(nerf_steps=60, views=96, width=40, height=30, chunk_size=8, epochs=60, batch_size=16,
                train_frames=24, test_frames=24)
SHORT = JobShape(nerf_steps=40, views=32, width=32, height=24, chunk_size=8, epochs=6, batch_size=8,
                 train_frames=12, test_frames=12)


def pipeline_body(scene_id: str, shape: JobShape, mode: str, seed: int, final_share: float = FINAL_SHARE) -> dict:
    return {
        "kind": "pipeline",
        "scene_id": scene_id,
        "nerf": {"preset": "small", "steps": shape.nerf_steps},
        "poses": {"parameters": {"grid": "2d", "r_v": 8, "t_sigma": 20.0, "d_max_m": 8.0, "d_sigma_m": 1.0,
                                 "e_max_m": 1.0, "theta_deg": 15.0}, "n": shape.views, "seed": 0},
        "render": {"resolution": {"width": shape.width, "height": shape.height}, "chunk_size": shape.chunk_size},
        "regressor": {"backbone": "mobilenet_v3_small", "epochs": shape.epochs, "batch_size": shape.batch_size,
                      "seed": seed, "mode": mode, "final_share": final_share},
    }


def stamp(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def stage_span(job: dict, name: str) -> float:
    stage = next(s for s in job["stages"] if s["name"] == name)
    return stamp(stage["finished_at"]) - stamp(stage["started_at"])


def run_job(farm: Farm, scene_id: str, shape: JobShape, mode: str, seed: int, final_share: float) -> Row:
    job_id = farm.submit(pipeline_body(scene_id, shape, mode, seed, final_share))
    job = farm.wait_job(job_id, 3600)
    if job["state"] != "succeeded":
        raise SystemExit(f"{mode} seed {seed}: job {job_id} {job['state']}: {job.get('error')}\n{farm.logs()}")
    metrics = json.loads(farm.store().get_bytes(f"jobs/{job_id}/metrics.json"))
    timeline, started = metrics["timeline"], stamp(job["timings"]["started_at"])
    return Row(mode=mode, seed=seed, total_s=stamp(job["timings"]["finished_at"]) - started,
               first_regressor_s=timeline["first_checkpoint_at"] - started,
               last_view_s=timeline["last_view_at"] - started, render_s=stage_span(job, "render"),
               train_s=stage_span(job, "train_regressor"), median_translation_m=metrics["median_translation_m"],
               steps=metrics["history"][-1]["steps"], synthetic_frames=metrics["synthetic_frames"])


def summarise(rows: list[Row], final_share: float = FINAL_SHARE) -> dict:
    """Per-seed reductions of the total (1 - streaming / batch), their mean and range; first-regressor times; the
    accuracy check (streaming's mean error inside batch's min..max over seeds)."""
    by = {(row.mode, row.seed): row for row in rows}
    seeds = sorted({row.seed for row in rows if ("batch", row.seed) in by and ("streaming", row.seed) in by})
    reductions = [1.0 - by["streaming", s].total_s / by["batch", s].total_s for s in seeds]
    bounds = [min(by["batch", s].render_s, (1 - final_share) * by["batch", s].train_s) / by["batch", s].total_s
              for s in seeds]
    batch_errors = [by["batch", s].median_translation_m for s in seeds]
    streaming_errors = [by["streaming", s].median_translation_m for s in seeds]
    mean_streaming = statistics.fmean(streaming_errors) if seeds else None
    return {
        "seeds": seeds,
        "total_reduction_per_seed": reductions,
        "total_reduction_mean": statistics.fmean(reductions) if seeds else None,
        "total_reduction_range": [min(reductions), max(reductions)] if seeds else None,
        "overlap_bound_per_seed": bounds,
        "first_regressor_s": {mode: [by[mode, s].first_regressor_s for s in seeds] for mode in MODES},
        "last_view_s": {mode: [by[mode, s].last_view_s for s in seeds] for mode in MODES},
        "median_translation_m": {"batch": batch_errors, "streaming": streaming_errors},
        "streaming_error_within_batch_spread": (min(batch_errors) <= mean_streaming <= max(batch_errors))
        if seeds else None,
        "goal_total_reduction": GOAL_REDUCTION,
        "meets_goal": bool(seeds) and statistics.fmean(reductions) >= GOAL_REDUCTION,
    }


def machine() -> dict:
    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "load_avg_at_start": list(os.getloadavg())}


def print_table(rows: list[Row], summary: dict) -> None:
    print(f"{'mode':<10} {'seed':>4} {'total s':>8} {'1st reg s':>9} {'last view s':>11} {'render s':>8} "
          f"{'train s':>8} {'median m':>9} {'steps':>5}")
    for row in rows:
        print(f"{row.mode:<10} {row.seed:>4} {row.total_s:>8.1f} {row.first_regressor_s:>9.1f} "
              f"{row.last_view_s:>11.1f} {row.render_s:>8.1f} {row.train_s:>8.1f} "
              f"{row.median_translation_m:>9.3f} {row.steps:>5}")
    if summary["seeds"]:
        low, high = summary["total_reduction_range"]
        print(f"total shorter by {summary['total_reduction_mean']:.1%} (seeds {low:.1%}..{high:.1%}; goal "
              f"{GOAL_REDUCTION:.0%}: {'met' if summary['meets_goal'] else 'missed'}); streaming error inside batch's "
              f"seed spread: {summary['streaming_error_within_batch_spread']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--short", action="store_true", help="one seed of a smaller job (a quick check)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--final-share", type=float, default=FINAL_SHARE,
                        help="the streaming trainer's final_share (batch mode ignores it)")
    parser.add_argument("--resummarise", action="store_true", help="recompute the summary of --out from its rows")
    args = parser.parse_args()
    if args.resummarise:
        document = json.loads(args.out.read_text())
        rows = [Row(**row) for row in document["rows"]]
        document.update(summarise(rows, document.get("final_share", FINAL_SHARE)))
        print_table(rows, document)
        args.out.write_text(json.dumps(document, indent=2) + "\n")
        return
    shape, seeds = (SHORT, [0]) if args.short else (FULL, args.seeds)
    info = machine()
    from lens_core.datasets.toyworld import make_scene, write_scene

    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="lens-streaming-") as tmp:
        workdir = Path(tmp)
        options = FarmOptions(workers=gpu_workers(1, CPU_WORKER, TRAINER), worker_env=ONE_THREAD, poll_s=0.5)
        with Farm(workdir, options) as farm:
            folder = workdir / "toyworld"
            write_scene(make_scene("indoor", n_train=shape.train_frames, n_test=shape.test_frames, width=80,
                                   height=60), folder, progress=False)
            scene_id = farm.upload_scene(scene_archive(folder), "streaming-bench-toyworld")
            if farm.wait_scene(scene_id)["validation"]["status"] != "valid":
                raise SystemExit("the toy scene did not validate")
            for seed in seeds:
                for mode in (MODES if seed % 2 == 0 else MODES[::-1]):
                    started = time.monotonic()
                    rows.append(run_job(farm, scene_id, shape, mode, seed, args.final_share))
                    print(f"{mode} seed {seed}: {time.monotonic() - started:.0f} s", flush=True)
    rows.sort(key=lambda row: (row.seed, MODES.index(row.mode)))
    summary = summarise(rows, args.final_share)
    print_table(rows, summary)
    document = {
        "bench": "streaming_trainer", "machine": info, "command": " ".join(["python", *sys.argv]),
        "job": asdict(shape), "final_share": args.final_share, "threads_per_worker": 1,
        "rows": [asdict(row) for row in rows], **summary,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
