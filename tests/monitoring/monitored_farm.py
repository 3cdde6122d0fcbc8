"""A real farm with a real Prometheus scraping it, run through one scenario per session.

The farm is the test harness's own processes (tests/api/farm_servers.py, tests/farm_harness.py): uvicorn serving
the API (SQLite, a local store, the machine's Redis db 13 under a key prefix of its own) and one `lens worker` on
every queue, exporting its metrics on a free loopback port. Prometheus (Debian's binary, tests/monitoring/
prometheus_server.py) scrapes the API's /metrics with an API key and the worker's port every second.

The scenario (`MonitoredRun`), so that every series the tests read has moved:
1. with no worker running, a render job of priority 8 is submitted: its `lens.plan_render` waits in the cpu queue
   until Prometheus has seen `lens_queue_depth{queue="cpu", priority="8"} == 1`;
2. the worker starts and renders the job: 8 views of 24 x 18 in 4 chunks of 2;
3. once Prometheus has seen `lens_views_rendered_total == 8`, a second job of the same size runs (16 views in all),
   and a third fails at its first chunk (its checkpoint has metadata and no weights: lens_core's
   NerfCheckpointError, a ValueError, so reason `invalid_input`, not retried).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

TESTS = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(TESTS / "api"))
sys.path.insert(0, str(TESTS / "workers"))
sys.path.insert(0, str(TESTS))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from farm_harness import WorkerProcess  # noqa: E402
from farm_servers import ApiServer, free_port  # noqa: E402
from prometheus_server import PrometheusServer  # noqa: E402
from tiny_nerf import tiny_nerf_config  # noqa: E402

VIEWS, CHUNK = 8, 2
WIDTH, HEIGHT = 24, 18
RAYS_PER_VIEW = WIDTH * HEIGHT  # 432
RENDER_CHUNK_TASKS = 2 * VIEWS // CHUNK + VIEWS // CHUNK
"""8 chunks of the two good jobs + the failed job's 4 (one fails, three see the failed job and stop) = 12."""
JOB_PRIORITY = 8
WORKER_NAME = "mon1"
CHECKPOINT_PREFIX = "monitoring/checkpoint/"
BROKEN_PREFIX = "monitoring/broken-checkpoint/"


@dataclass
class MonitoredRun:
    """The farm, Prometheus, and what the scenario did."""

    api: ApiServer
    key: str
    worker: WorkerProcess
    worker_metrics_url: str
    prometheus: PrometheusServer
    job_ids: list[str]
    failed_job_id: str
    depth_seen_while_queued: float


def _tiny_checkpoint(api: ApiServer, workdir: Path) -> tuple[str, str, list]:
    """Train the 2x16 NeRF-W of tests/workers (2 iterations) on a 16x12 toy world and store it; also store its
    metadata alone under another prefix (a broken checkpoint: planning reads the metadata and succeeds, the first
    chunk finds no weights). The two URIs and 4 poses."""
    from lens_core.datasets.toyworld import make_scene
    from lens_core.nerf.train import train_nerf
    from services.storage import open_store
    from workers.files import upload_folder

    scene = make_scene("outdoor", n_train=4, n_test=1, width=16, height=12)
    folder = workdir / "checkpoint"
    train_nerf(scene, tiny_nerf_config(), folder, device="cpu", progress=False)
    store = open_store(api.env["LENS_STORAGE_URL"])
    upload_folder(store, folder, CHECKPOINT_PREFIX, last=("checkpoint.json",))
    store.put_bytes(BROKEN_PREFIX + "checkpoint.json", (folder / "checkpoint.json").read_bytes(), "application/json")
    return (store.uri(CHECKPOINT_PREFIX + "checkpoint.json"), store.uri(BROKEN_PREFIX + "checkpoint.json"),
            [pose.tolist() for pose in scene.poses[:4]])


def _render_body(checkpoint_uri: str, poses: list) -> dict:
    return {"kind": "render", "checkpoint": {"uri": checkpoint_uri}, "priority": JOB_PRIORITY,
            "poses": [{"matrix": pose} for pose in (poses + poses)[:VIEWS]],
            "resolution": {"width": WIDTH, "height": HEIGHT}, "chunk_size": CHUNK}


def _submit(client: httpx.Client, body: dict) -> str:
    response = client.post("/v1/jobs", json=body)
    assert response.status_code == 202, response.text
    return response.json()["id"]


def _wait_job(client: httpx.Client, job_id: str, state: str, timeout_s: float, logs) -> dict:
    deadline = time.monotonic() + timeout_s
    job = {}
    while time.monotonic() < deadline:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["state"] in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(0.2)
    assert job.get("state") == state, f"{job}\n{logs()}"
    return job


def _run(workdir: Path, cleanups: list) -> MonitoredRun:
    started = time.monotonic()

    def mark(what: str) -> None:
        print(f"[monitoring] {time.monotonic() - started:6.1f} s  {what}", file=sys.stderr)

    api = ApiServer(workdir, f"sqlite:///{workdir / 'lens.db'}")
    cleanups += [api.clear_broker, api.stop]
    key = api.create_key("prometheus")
    key_file = workdir / "prometheus-api-key"
    key_file.write_text(key)
    metrics_port = free_port()
    (workdir / "prometheus").mkdir()
    prometheus = PrometheusServer(workdir / "prometheus", free_port(), [
        {"job_name": "lens-api", "metrics_path": "/metrics",
         "authorization": {"type": "Bearer", "credentials_file": str(key_file)},
         "static_configs": [{"targets": [f"127.0.0.1:{api.port}"]}]},
        {"job_name": "lens-workers", "static_configs": [{"targets": [f"127.0.0.1:{metrics_port}"]}]},
    ])
    cleanups.append(prometheus.stop)
    checkpoint_uri, broken_uri, poses = _tiny_checkpoint(api, workdir)
    client = httpx.Client(base_url=api.base_url, timeout=30, headers={"Authorization": f"Bearer {key}"})
    cleanups.append(client.close)

    mark("farm and prometheus up, checkpoint stored")
    first = _submit(client, _render_body(checkpoint_uri, poses))
    queued = f'lens_queue_depth{{queue="cpu", priority="{JOB_PRIORITY}"}}'
    depth = prometheus.wait_for(queued, lambda value: value == 1, 30, "the plan task waiting in the cpu queue")

    env = {**api.env, "LENS_RETRY_DELAY_S": "0.2", "LENS_HEARTBEAT_INTERVAL_S": "1", "LENS_RECONCILE_INTERVAL_S": "0",
           "LENS_METRICS_PORT": str(metrics_port), "LENS_METRICS_ADDR": "127.0.0.1"}
    worker = WorkerProcess(workdir, env, WORKER_NAME, ["worker", "--queues", "gpu,cpu,train"])
    worker.start()
    cleanups.append(worker.stop)
    mark("queue depth seen")
    worker.wait_ready()
    mark("worker ready")
    logs = lambda: worker.log.read_text(errors="replace")[-4000:]  # noqa: E731
    _wait_job(client, first, "succeeded", 90, logs)
    prometheus.wait_for("sum(lens_views_rendered_total)", lambda value: value == VIEWS, 30, "the first job's views")

    mark("first job seen")
    second = _submit(client, _render_body(checkpoint_uri, poses))
    failed = _submit(client, _render_body(broken_uri, poses))
    _wait_job(client, second, "succeeded", 90, logs)
    failed_job = _wait_job(client, failed, "failed", 60, logs)
    assert failed_job["error"]["reason"] == "invalid_input", failed_job
    # Wait for a scrape of each exporter taken after the last task: the worker's task counters at their final
    # values (a task's duration is recorded after everything else it does), the job store's final counts.
    for promql, expected, what in (
        ('sum(lens_task_duration_seconds_count{task="lens.render_chunk"})', RENDER_CHUNK_TASKS, "every chunk task"),
        ('sum(lens_task_duration_seconds_count{task="lens.finalize_render"})', 2, "both finalisers"),
        ('sum(lens_jobs{kind="render", state="succeeded"})', 2, "the succeeded jobs in the job store"),
        ('sum(lens_jobs{kind="render", state="failed"})', 1, "the failed job in the job store"),
    ):
        prometheus.wait_for(promql, lambda value, expected=expected: value == expected, 30, what)
    # increase() and rate() need two samples of a series in their range: wait for a second scrape of the failure
    # counters, which first appear at the failure itself.
    for promql in ("sum(count_over_time(lens_stage_failures_total[10m]))",
                   "sum(count_over_time(lens_render_chunk_failures_total[10m]))"):
        prometheus.wait_for(promql, lambda value: value >= 2, 30, "two scrapes of the failure counters")
    mark("all seen")
    return MonitoredRun(api=api, key=key, worker=worker, worker_metrics_url=f"http://127.0.0.1:{metrics_port}/metrics",
                        prometheus=prometheus, job_ids=[first, second], failed_job_id=failed,
                        depth_seen_while_queued=depth)


def monitored_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[MonitoredRun]:
    """The scenario, run once; everything it started is stopped afterwards (the `monitored` fixture)."""
    cleanups: list = []
    try:
        yield _run(tmp_path_factory.mktemp("monitoring"), cleanups)
    finally:
        for cleanup in reversed(cleanups):
            cleanup()
