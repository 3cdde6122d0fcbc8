"""Render farm scaling: throughput of 1 against 2 gpu worker processes on the same render job, and the per-chunk
queue overhead against render time.

It trains a small NeRF-W on a toy world (lens_core "fast" preset), stores the checkpoint, then for each worker
count starts Redis-backed `lens worker --queues gpu --concurrency 1` processes (1 torch thread each) plus one
`cpu` worker, runs a warm-up render job (each worker loads torch and the checkpoint), and times one render job of
V views in chunks of C, sent through `services.dispatch` exactly as the API sends it. The job store is SQLite and
the object store a local folder, so the numbers are the farm's own costs.

From each chunk's timing report (`jobs/{id}/render/chunks/*.json`) and the ledger:
- throughput = views / (last view stored - first chunk sent);
- per-chunk overhead = queue gap (from the moment the chunk could start, i.e. when it was sent or when its worker
  finished its previous chunk, to the task starting) + claim + per-view progress and cancel checks + completion;
  `overhead_fraction` = total overhead / total render time (headline: the 1-worker run, where no chunk waits for
  a free worker behind another).

Each repeat (`--repeats`) measures 1 then 2 workers back to back; the headline `scaling_ratio` is the median of
the repeats' ratios (the 2 cores also run Redis, the cpu worker and this script, so a busy neighbour moves a single
ratio by a tenth). Writes bench/results/farm_scaling.json (machine, command, rows; `scaling_ratios`, headline
`scaling_ratio` and `overhead_fraction`; goals: ratio >= 1.8, overhead < 2 %).

    .venv/bin/python bench/farm_scaling.py --short        # a quick check (about a minute)
    .venv/bin/python bench/farm_scaling.py                 # the full run: 96 views of 64x48 in chunks of 8
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT / "tests"))

from farm_harness import RedisProcess, WorkerProcess  # noqa: E402

from lens_client.documents import ChunkReport  # noqa: E402

RESULTS = REPO_ROOT / "bench" / "results" / "farm_scaling.json"
GOAL_SCALING = 1.8
GOAL_OVERHEAD = 0.02


@dataclass
class Row:
    gpu_workers: int
    views: int
    chunk_size: int
    resolution: str
    render_phase_s: float
    views_per_s: float
    chunks_per_worker: dict
    render_s: float
    store_s: float
    overhead_s: float
    overhead_fraction: float
    queue_gap_ms_median: float
    bookkeeping_ms_per_view: float


def toy_scene():
    from lens_core.datasets.toyworld import make_scene

    return make_scene("outdoor", n_train=8, n_test=1, width=32, height=24)


def train_checkpoint(scene, folder: Path, steps: int) -> Path:
    """A lens_core "fast" NeRF-W trained for `steps` iterations on `scene`."""
    import torch

    from lens_core.nerf.config import preset
    from lens_core.nerf.train import train_nerf

    torch.set_num_threads(1)
    config = preset("fast")
    config = config.replace(train=dataclasses.replace(config.train, iterations=steps, checkpoint_every=0,
                                                      eval_views=1))
    return train_nerf(scene, config, folder, device="cpu", progress=False).checkpoint


class Bench:
    def __init__(self, workdir: Path, args: argparse.Namespace) -> None:
        from services.db import Database
        from services.storage import LocalStore

        self.workdir, self.args = workdir, args
        self.redis = RedisProcess(workdir)
        self.database_url = f"sqlite:///{workdir / 'lens.db'}"
        self.db = Database(self.database_url)
        self.db.migrate()
        self.store = LocalStore(workdir / "storage")
        self.env = {**os.environ, "LENS_DATA_DIR": str(workdir), "LENS_DATABASE_URL": self.database_url,
                    "LENS_STORAGE_URL": self.store.url, "LENS_BROKER_URL": self.redis.url,
                    "LENS_HEARTBEAT_INTERVAL_S": "1", "OMP_NUM_THREADS": "1", "LENS_TORCH_THREADS": "1"}

    def close(self) -> None:
        self.db.dispose()
        self.redis.stop()

    def add_checkpoint(self, folder: Path) -> str:
        from services.contracts import JobState
        from services.db import Job, JobStage
        from services.storage.keys import checkpoint_prefix
        from workers.files import upload_folder

        with self.db.session() as session:
            job = Job(kind="nerf_train", state=JobState.succeeded.value, request={}, request_hash="",
                      stages=[JobStage(position=0, name="nerf_train", state=JobState.succeeded.value)])
            session.add(job)
            session.flush()
            job_id = job.id
        upload_folder(self.store, folder, checkpoint_prefix(job_id), last=("checkpoint.json",))
        return job_id

    def render(self, nerf_job: str, poses: list, chunk_size: int, width: int, height: int) -> str:
        """Create a render job as the API does and send its entry task; wait for it; its id."""
        from services.api.schemas.jobs import RenderJobCreate
        from services.contracts import JobPayload, TaskName
        from services.db import Job, JobStage, utcnow
        from services.dispatch import Dispatcher

        body = RenderJobCreate(kind="render", checkpoint={"job_id": nerf_job}, poses=[p.tolist() for p in poses],
                               resolution={"width": width, "height": height}, chunk_size=chunk_size)
        with self.db.session() as session:
            job = Job(kind="render", request=body.model_dump(mode="json"), request_hash="", depends_on=[nerf_job],
                      dispatched_at=utcnow(), stages=[JobStage(position=0, name="render")])
            session.add(job)
            session.flush()
            job_id = job.id
        dispatcher = Dispatcher(self.redis.url)
        dispatcher.send(TaskName.plan_render, JobPayload(job_id=job_id), job_id)
        dispatcher.close()
        deadline = time.monotonic() + self.args.timeout
        while time.monotonic() < deadline:
            with self.db.session() as session:
                state = session.get(Job, job_id).state
            if state in ("succeeded", "failed", "cancelled"):
                if state != "succeeded":
                    raise RuntimeError(f"render job {job_id} {state}")
                return job_id
            time.sleep(1.0)  # the phase is timed from the chunk reports, not from this poll
        raise RuntimeError(f"render job {job_id} did not finish in {self.args.timeout} s")

    def measure(self, job_id: str, workers: int, views: int, chunk_size: int, resolution: str) -> Row:
        from sqlalchemy import select

        from services.db import RenderChunk
        from services.storage.keys import chunk_report_key

        with self.db.session() as session:
            ledger = {row.index: row.finished_at.timestamp() for row in
                      session.scalars(select(RenderChunk).where(RenderChunk.job_id == job_id))}
        reports = [ChunkReport.from_json(self.store.get_bytes(chunk_report_key(job_id, index)))
                   for index in sorted(ledger)]
        unsent = [report.index for report in reports if report.sent_at is None]
        if unsent:
            raise RuntimeError(f"render job {job_id}: chunk reports {unsent} have no sent_at (no sent header)")
        previous_end: dict[str, float] = {}
        gaps, overhead, per_worker = [], 0.0, {}
        for report in sorted(reports, key=lambda r: r.task_started_at):
            worker = report.worker_name
            per_worker[worker] = per_worker.get(worker, 0) + 1
            ready = max(report.sent_at, previous_end.get(worker, 0.0))
            gap = max(report.task_started_at - ready, 0.0)
            claim = report.began_at - report.task_started_at
            completion = ledger[report.index] - report.views_done_at
            gaps.append(gap)
            overhead += gap + claim + report.bookkeeping_s + completion
            previous_end[worker] = ledger[report.index]
        phase = max(r.views_done_at for r in reports) - min(r.sent_at for r in reports)
        render_s = sum(r.render_s for r in reports)
        gaps.sort()
        return Row(
            gpu_workers=workers, views=views, chunk_size=chunk_size, resolution=resolution,
            render_phase_s=round(phase, 3), views_per_s=round(views / phase, 3), chunks_per_worker=per_worker,
            render_s=round(render_s, 3), store_s=round(sum(r.store_s for r in reports), 3),
            overhead_s=round(overhead, 4), overhead_fraction=round(overhead / render_s, 5),
            queue_gap_ms_median=round(1000 * gaps[len(gaps) // 2], 2),
            bookkeeping_ms_per_view=round(1000 * sum(r.bookkeeping_s for r in reports) / views, 3),
        )

    def run(self, workers: int, nerf_job: str, poses, warmup_poses, repeat: int) -> Row:
        env = {**self.env, "LENS_CACHE_DIR": str(self.workdir / f"cache-{workers}-{repeat}")}
        logs = self.workdir / f"workers-{workers}-{repeat}"
        logs.mkdir()
        processes = [WorkerProcess(logs, env, f"gpu{i + 1}", ["worker", "--queues", "gpu"]) for i in range(workers)]
        processes.append(WorkerProcess(logs, env, "cpu1", ["worker", "--queues", "cpu"]))
        try:
            for process in processes:
                process.start()
            for process in processes:
                process.wait_ready()
            args = self.args
            self.render(nerf_job, warmup_poses, 1, args.width, args.height)  # every worker loads the checkpoint
            job_id = self.render(nerf_job, poses, args.chunk_size, args.width, args.height)
            return self.measure(job_id, workers, len(poses), args.chunk_size, f"{args.width}x{args.height}")
        finally:
            for process in processes:
                process.stop()


def machine() -> dict:
    import torch

    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor())
    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "cpu_model": model, "torch": torch.__version__, "cuda": torch.cuda.is_available(),
            "load_average_1m_before": round(os.getloadavg()[0], 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--short", action="store_true", help="16 views of 32x24 in chunks of 4, 4 NeRF steps")
    parser.add_argument("--views", type=int, default=96)
    parser.add_argument("--chunk-size", type=int, default=8)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--height", type=int, default=48)
    parser.add_argument("--nerf-steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=1, help="1-then-2-worker pairs; the headline is the median")
    parser.add_argument("--timeout", type=float, default=1800)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.short:
        args.views, args.chunk_size, args.width, args.height, args.nerf_steps = 16, 4, 32, 24, 4
    info = machine()
    workdir = Path(tempfile.mkdtemp(prefix="farm-scaling-"))
    bench = Bench(workdir, args)
    try:
        scene = toy_scene()
        nerf_job = bench.add_checkpoint(train_checkpoint(scene, workdir / "checkpoint", args.nerf_steps))
        poses = [scene.poses[i % len(scene)] for i in range(args.views)]  # the training views, over and over
        # Each repeat measures 1 then 2 workers back to back, so a ratio never mixes two states of the machine.
        pairs = [[bench.run(workers, nerf_job, poses, poses[: 2 * workers], repeat) for workers in (1, 2)]
                 for repeat in range(args.repeats)]
    finally:
        bench.close()
        shutil.rmtree(workdir, ignore_errors=True)
    info["load_average_1m_after"] = round(os.getloadavg()[0], 2)
    info["note"] = ("2 cores shared by the API, Redis, the cpu worker, the bench and the render workers"
                    if info["cpus"] <= 2 else "")
    ratios = [two.views_per_s / one.views_per_s for one, two in pairs]
    ratio = statistics.median(ratios)
    overhead = statistics.median(one.overhead_fraction for one, _ in pairs)
    result = {
        "machine": info,
        "command": " ".join(["python", "bench/farm_scaling.py", *sys.argv[1:]]),
        "mode": "short" if args.short else "full",
        "rows": [{"repeat": repeat, **asdict(row)} for repeat, pair in enumerate(pairs) for row in pair],
        "scaling_ratios": [round(r, 3) for r in ratios],
        "scaling_ratio": round(ratio, 3),
        "overhead_fraction": overhead,
        "goals": {"scaling_ratio_at_least": GOAL_SCALING, "overhead_fraction_below": GOAL_OVERHEAD},
        "goals_met": {"scaling": ratio >= GOAL_SCALING, "overhead": overhead < GOAL_OVERHEAD},
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"{'repeat':>6} {'workers':>7} {'views/s':>8} {'phase s':>8} {'render s':>9} {'overhead %':>10} "
          f"{'gap ms':>7} {'book ms/view':>12}  chunks")
    for repeat, pair in enumerate(pairs):
        for row in pair:
            print(f"{repeat:>6} {row.gpu_workers:>7} {row.views_per_s:>8.3f} {row.render_phase_s:>8.1f} "
                  f"{row.render_s:>9.1f} {100 * row.overhead_fraction:>10.2f} {row.queue_gap_ms_median:>7.2f} "
                  f"{row.bookkeeping_ms_per_view:>12.3f}  {row.chunks_per_worker}")
    print(f"scaling ratio per repeat {', '.join(f'{r:.2f}' for r in ratios)}; median {ratio:.2f} "
          f"(goal >= {GOAL_SCALING}); overhead {100 * overhead:.2f} % (goal < {100 * GOAL_OVERHEAD:g} %); "
          f"wrote {args.out}")


if __name__ == "__main__":
    main()
