"""Soak: 50 concurrent clients submit small jobs of every kind of worker and poll them for about 5 minutes while
workers of every kind are SIGKILLed at random and started again and some jobs are cancelled; then every job's end
state is checked, and every finished dataset view by view.

The farm is the fault tests' (tests/farm_harness.py with tests/faults/faultfarm.py's options) plus the trainer and
a toy-world scene, all real processes: Redis on its own port, a scratch PostgreSQL database, moto's S3 server
(behind a TCP proxy), uvicorn, G gpu workers, one cpu worker running the reconciler and one trainer, with short
leases. Each client loops: POST a job, then GET it every P seconds until it ends. Most clients submit render jobs of
V views (the tiny NeRF-W, 32x24, chunks of C: gpu workers, planned and finalised on the cpu worker); `--pipeline-
clients` of them submit micro pipeline jobs (NeRF-W steps on the trainer, virtual cameras on the cpu worker,
renders on the gpu workers, a CoordiNet epoch and its ONNX export on the trainer). Each submitted job is cancelled,
with probability `--cancel-fraction`, U(0, X) seconds after it was accepted. A chaos loop kills a random worker
(each gpu worker three times as often as the cpu worker or the trainer) every U(K/2, 3K/2) seconds and starts it
again one second later. When the time is up, submitting stops, the chaos stops, and the jobs still running get up
to D minutes to finish.

Then, for every job: its state (hung: not ended after the drain; cancelled: only a job the soak cancelled may end
so), and for each succeeded one the views in S3 against the ones expected (lost: missing; duplicated: an object
under views/ that should not be there, or a view listed twice in the dataset manifest), the manifest sizes against
the store, the ledger's attempts, and for a pipeline its exported regressor.

Prints a table and writes bench/results/soak.json (machine, command, rows: one per request kind; headline
jobs_submitted, jobs_completed, jobs_cancelled, jobs_hung, views_lost, views_duplicated, p99_ms, http_5xx; goals
0 lost, 0 duplicated, 0 hung, 0 5xx, every job the soak did not cancel completed).

    .venv/bin/python -u bench/soak.py                  # the full run: 5 minutes, 50 clients
    .venv/bin/python -u bench/soak.py --minutes 0.5    # a smoke test
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import random
import shutil
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Awaitable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import httpx

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT / "tests" / "faults"))
sys.path.insert(0, str(REPO_ROOT / "tests"))

from farm_harness import TRAINER, Farm, micro_pipeline_body  # noqa: E402
from faultfarm import fault_farm_options  # noqa: E402

RESULTS = REPO_ROOT / "bench" / "results" / "soak.json"
TERMINAL = ("succeeded", "failed", "cancelled")


@dataclass
class Row:
    """Latency of one kind of request over the whole run."""

    request: str
    count: int
    http_5xx: int
    other_errors: int
    """4xx answers and transport errors (no answer)."""
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float


@dataclass
class Tally:
    """What the clients saw."""

    latencies: dict[str, list[float]] = field(default_factory=lambda: {"submit": [], "poll": [], "cancel": []})
    statuses: dict[str, Counter] = field(
        default_factory=lambda: {"submit": Counter(), "poll": Counter(), "cancel": Counter()})
    submitted: list[str] = field(default_factory=list)
    kinds: dict[str, str] = field(default_factory=dict)
    """Job id -> its kind (render or pipeline)."""
    cancelled: set[str] = field(default_factory=set)
    """Jobs the soak asked to cancel (whatever the answer: a job that had already ended answers 409)."""
    final: dict[str, str] = field(default_factory=dict)
    """Job id -> last state a client saw."""

    def record(self, kind: str, started: float, status: int | str) -> None:
        self.latencies[kind].append((time.perf_counter() - started) * 1000)
        self.statuses[kind][status] += 1


def percentile(sorted_values: list[float], q: float) -> float:
    """Nearest-rank percentile: the smallest value with at least q% of the values at or below it."""
    if not sorted_values:
        return 0.0
    rank = max(1, -(-len(sorted_values) * q // 100))  # ceil(n q / 100)
    return sorted_values[int(rank) - 1]


def render_body(farm: Farm, args: argparse.Namespace) -> dict:
    return farm.render_body(args.views, args.chunk_size, 32, 24)


async def timed(tally: Tally, kind: str, request: Awaitable[httpx.Response]) -> httpx.Response | None:
    """Await `request`, recording its latency and status (or transport error: None) under `kind`."""
    started = time.perf_counter()
    try:
        response = await request
    except httpx.TransportError:
        tally.record(kind, started, "transport_error")
        return None
    tally.record(kind, started, response.status_code)
    return response


async def cancel_later(http: httpx.AsyncClient, job_id: str, delay_s: float, tally: Tally) -> None:
    """POST the job's cancel after `delay_s` (a job that ended meanwhile answers 409)."""
    await asyncio.sleep(delay_s)
    tally.cancelled.add(job_id)
    await timed(tally, "cancel", http.post(f"/v1/jobs/{job_id}/cancel"))


async def client(http: httpx.AsyncClient, body: dict, deadline: float, args: argparse.Namespace, tally: Tally,
                 rng: random.Random, cancels: list[asyncio.Task]) -> None:
    """Submit, poll until the job ends (cancelling it meanwhile, sometimes), again, until `deadline`."""
    while time.monotonic() < deadline:
        response = await timed(tally, "submit", http.post("/v1/jobs", json=body))
        if response is None or response.status_code != 202:
            await asyncio.sleep(args.poll_s)
            continue
        job_id = response.json()["id"]
        tally.submitted.append(job_id)
        tally.kinds[job_id] = body["kind"]
        if rng.random() < args.cancel_fraction:
            cancels.append(asyncio.create_task(
                cancel_later(http, job_id, rng.uniform(0, args.cancel_within_s), tally)))
        while time.monotonic() < deadline:
            await asyncio.sleep(args.poll_s)
            response = await timed(tally, "poll", http.get(f"/v1/jobs/{job_id}"))
            if response is not None and response.status_code == 200:
                tally.final[job_id] = response.json()["state"]
                if tally.final[job_id] in TERMINAL:
                    break


async def chaos(farm: Farm, deadline: float, args: argparse.Namespace, kills: Counter) -> None:
    """Kill a random worker of any kind every U(K/2, 3K/2) s and start it again a second later."""
    rng = random.Random(args.seed)
    trainer = next(worker for worker in farm.workers if worker.name == TRAINER.name)
    workers = [*farm.gpu, *farm.gpu, *farm.gpu, farm.cpu, trainer]  # each gpu worker 3 times as likely
    while True:
        pause = rng.uniform(args.kill_every_s / 2, 3 * args.kill_every_s / 2)
        if time.monotonic() + pause >= deadline:
            return
        await asyncio.sleep(pause)
        worker = rng.choice(workers)
        if worker.alive():
            worker.kill()
            kills[worker.name] += 1
            await asyncio.sleep(1.0)
            worker.start()


async def drive(farm: Farm, args: argparse.Namespace) -> tuple[Tally, Counter, float]:
    tally, kills = Tally(), Counter()
    deadline = time.monotonic() + args.minutes * 60
    headers = {"Authorization": farm.http.headers["Authorization"]}
    limits = httpx.Limits(max_connections=args.clients)
    async with httpx.AsyncClient(base_url=str(farm.http.base_url), headers=headers, timeout=60,
                                 limits=limits) as http:
        render = render_body(farm, args)
        pipeline = micro_pipeline_body(farm.scene_id, nerf_steps=args.nerf_steps, views=args.views, size=(32, 24),
                                       chunk_size=args.chunk_size)
        bodies = [pipeline if i < args.pipeline_clients else render for i in range(args.clients)]
        cancels: list[asyncio.Task] = []
        started = time.monotonic()
        await asyncio.gather(chaos(farm, deadline, args, kills),
                             *(client(http, body, deadline, args, tally, random.Random(f"{args.seed}-{i}"), cancels)
                               for i, body in enumerate(bodies)))
        await asyncio.gather(*cancels)
    return tally, kills, time.monotonic() - started


def drain(farm: Farm, tally: Tally, minutes: float) -> float:
    """Restart any dead worker, then wait for the submitted jobs to end (at most `minutes`); seconds waited."""
    started = time.monotonic()
    farm.ensure_healthy()
    deadline = started + minutes * 60
    pending = list(tally.submitted)
    while pending and time.monotonic() < deadline:
        states = {job_id: farm.job(job_id)["state"] for job_id in pending}
        tally.final.update(states)
        pending = [job_id for job_id, state in states.items() if state not in TERMINAL]
        if pending:
            time.sleep(0.5)
    return time.monotonic() - started


def audit(farm: Farm, tally: Tally, views: int, chunk_size: int) -> dict:
    """Check every submitted job's end and dataset against its request (see the module docstring)."""
    from services.storage.keys import regressor_key, view_key

    store = farm.store(direct=True)
    lost = duplicated = manifest_mismatches = ledger_mismatches = missing_regressors = 0
    attempts = chunks = completed = cancelled = hung = cancelled_unasked = 0
    failures: Counter = Counter()
    for job_id in tally.submitted:
        job = farm.job(job_id)
        if job["state"] not in TERMINAL:
            hung += 1
            failures[f"hung {tally.kinds[job_id]}: {job['state']} at {job.get('stage')}"] += 1
            continue
        if job["state"] == "cancelled":
            cancelled += 1
            cancelled_unasked += job_id not in tally.cancelled
            continue
        if job["state"] != "succeeded":
            failures[f"{tally.kinds[job_id]} {job['state']}: {(job.get('error') or {}).get('reason', '-')}"] += 1
            continue
        completed += 1
        expected = [view_key(job_id, i) for i in range(views)]
        stored = {info.key: info.size for info in store.list(f"jobs/{job_id}/")}
        present = [key for key in stored if "/views/" in key]
        lost += sum(key not in stored for key in expected)
        dataset = json.loads(store.get_bytes(f"jobs/{job_id}/dataset.json"))
        frames = [frame["key"] for frame in dataset["metadata"]["synthetic"]["frames"]]
        duplicated += len(set(present) - set(expected)) + (len(frames) - len(set(frames)))
        lost += len(set(expected) - set(frames))
        manifest = json.loads(store.get_bytes(f"jobs/{job_id}/manifest.json"))
        manifest_mismatches += sum(stored.get(item["key"]) != item["size"] for item in manifest["objects"])
        if tally.kinds[job_id] == "pipeline":
            missing_regressors += regressor_key(job_id, "regressor.onnx") not in stored
        ledger = farm.chunks(job_id)
        chunks += len(ledger)
        attempts += sum(chunk.attempts for chunk in ledger)
        tiling = [(first, min(chunk_size, views - first)) for first in range(0, views, chunk_size)]
        ledger_mismatches += [(c.first_pose, c.pose_count) for c in ledger] != tiling or \
            any(c.state != "succeeded" for c in ledger)
    return {"jobs_completed": completed, "jobs_cancelled": cancelled, "jobs_hung": hung,
            "jobs_cancelled_unasked": cancelled_unasked, "views_lost": lost, "views_duplicated": duplicated,
            "manifest_mismatches": manifest_mismatches, "ledger_mismatches": ledger_mismatches,
            "regressors_missing": missing_regressors, "chunks": chunks, "chunk_attempts": attempts,
            "jobs_not_completed": dict(failures)}


def rows_of(tally: Tally) -> list[Row]:
    names = {"submit": "POST /v1/jobs", "poll": "GET /v1/jobs/{id}", "cancel": "POST /v1/jobs/{id}/cancel"}
    rows = []
    for kind in ("submit", "poll", "cancel", "all"):
        kinds = ("submit", "poll", "cancel") if kind == "all" else (kind,)
        latencies = sorted(value for k in kinds for value in tally.latencies[k])
        statuses = sum((tally.statuses[k] for k in kinds), Counter())
        server_errors = sum(n for status, n in statuses.items() if isinstance(status, int) and status >= 500)
        # A cancel of a job that had already ended answers 409: an answer, not an error.
        ok = sum(n for k in kinds for status, n in tally.statuses[k].items()
                 if status in (200, 202) or (k == "cancel" and status == 409))
        rows.append(Row(request=names.get(kind, "all"), count=len(latencies), http_5xx=server_errors,
                        other_errors=sum(statuses.values()) - ok - server_errors,
                        p50_ms=round(percentile(latencies, 50), 2), p90_ms=round(percentile(latencies, 90), 2),
                        p99_ms=round(percentile(latencies, 99), 2), max_ms=round(max(latencies, default=0.0), 2)))
    return rows


def machine() -> dict:
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor())
    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "cpu_model": model, "load_average_1m_before": round(os.getloadavg()[0], 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=5.0, help="how long clients submit (default 5)")
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--views", type=int, default=8, help="views per render job")
    parser.add_argument("--chunk-size", type=int, default=2)
    parser.add_argument("--gpu-workers", type=int, default=2)
    parser.add_argument("--pipeline-clients", type=int, default=4,
                        help="clients that submit micro pipeline jobs instead of render jobs")
    parser.add_argument("--nerf-steps", type=int, default=2, help="NeRF-W steps of a pipeline job")
    parser.add_argument("--cancel-fraction", type=float, default=0.1, help="share of jobs cancelled after acceptance")
    parser.add_argument("--cancel-within-s", type=float, default=6.0,
                        help="a cancelled job is cancelled U(0, this) seconds after it was accepted")
    parser.add_argument("--poll-s", type=float, default=0.5, help="seconds between two polls of a job")
    parser.add_argument("--kill-every-s", type=float, default=10.0, help="mean seconds between two kills")
    parser.add_argument("--drain-minutes", type=float, default=5.0, help="most time the last jobs get to finish")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    info = machine()
    workdir = Path(tempfile.mkdtemp(prefix="soak-"))
    from lens_core.datasets.toyworld import toy_world_config

    options = fault_farm_options(args.gpu_workers)
    options = replace(options, workers=(*options.workers, TRAINER),
                      scene=toy_world_config("outdoor", n_train=8, n_test=2, width=32, height=24))
    farm = Farm(workdir, options)
    try:
        farm.wait_scene(farm.scene_id)
        print(f"farm up: {args.gpu_workers} gpu workers, 1 cpu worker, 1 trainer; {args.clients} clients "
              f"({args.pipeline_clients} of pipelines) for {args.minutes:g} min", flush=True)
        tally, kills, driven_s = asyncio.run(drive(farm, args))
        drained_s = drain(farm, tally, args.drain_minutes)
        audited = audit(farm, tally, args.views, args.chunk_size)
    finally:
        farm.stop()
        shutil.rmtree(workdir, ignore_errors=True)
    info["load_average_1m_after"] = round(os.getloadavg()[0], 2)
    rows = rows_of(tally)
    everything = rows[-1]
    headline = {
        "jobs_submitted": len(tally.submitted),
        "jobs_completed": audited["jobs_completed"],
        "jobs_by_kind": dict(Counter(tally.kinds.values())),
        "jobs_cancelled": audited["jobs_cancelled"],
        "cancels_sent": len(tally.cancelled),
        "jobs_cancelled_unasked": audited["jobs_cancelled_unasked"],
        "jobs_hung": audited["jobs_hung"],
        "regressors_missing": audited["regressors_missing"],
        "views_expected": len(tally.submitted) * args.views,
        "views_lost": audited["views_lost"],
        "views_duplicated": audited["views_duplicated"],
        "manifest_mismatches": audited["manifest_mismatches"],
        "ledger_mismatches": audited["ledger_mismatches"],
        "p99_ms": everything.p99_ms,
        "http_5xx": everything.http_5xx,
        "worker_kills": dict(kills),
        "chunks": audited["chunks"],
        "chunk_attempts": audited["chunk_attempts"],
        "jobs_not_completed": audited["jobs_not_completed"],
        "submit_seconds": round(driven_s, 1),
        "drain_seconds": round(drained_s, 1),
    }
    goals_met = {"views_lost": headline["views_lost"] == 0, "views_duplicated": headline["views_duplicated"] == 0,
                 "http_5xx": headline["http_5xx"] == 0, "jobs_hung": headline["jobs_hung"] == 0,
                 "no_unasked_cancel": headline["jobs_cancelled_unasked"] == 0,
                 "regressors_missing": headline["regressors_missing"] == 0,
                 "all_jobs_completed": headline["jobs_completed"] + headline["jobs_cancelled"]
                 == headline["jobs_submitted"]}
    result = {"machine": info, "command": " ".join(["python", "bench/soak.py", *sys.argv[1:]]),
              "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
              "rows": [asdict(row) for row in rows],
              "statuses": {kind: {str(status): n for status, n in counts.items()}
                           for kind, counts in tally.statuses.items()},
              **headline, "goals_met": goals_met}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\n{'request':<28} {'count':>7} {'5xx':>5} {'other':>6} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} "
          f"{'max ms':>8}")
    for row in rows:
        print(f"{row.request:<28} {row.count:>7} {row.http_5xx:>5} {row.other_errors:>6} {row.p50_ms:>8.1f} "
              f"{row.p90_ms:>8.1f} {row.p99_ms:>8.1f} {row.max_ms:>8.1f}")
    print(f"\njobs submitted {headline['jobs_submitted']} {headline['jobs_by_kind']}, completed "
          f"{headline['jobs_completed']}, cancelled {headline['jobs_cancelled']} (of {headline['cancels_sent']} "
          f"cancels sent), hung {headline['jobs_hung']}; views lost "
          f"{headline['views_lost']}, duplicated {headline['views_duplicated']}; 5xx {headline['http_5xx']}; "
          f"kills {headline['worker_kills']}; chunk attempts {headline['chunk_attempts']} for "
          f"{headline['chunks']} chunks; not completed {headline['jobs_not_completed']}")
    print(f"goals met: {goals_met}; wrote {args.out}")


if __name__ == "__main__":
    main()
