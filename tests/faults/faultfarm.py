"""A farm of real processes that the fault tests break on purpose: Redis on a fixed port (killed and started
again, empty), moto's S3 server behind a TCP proxy (killed for an outage, moto keeps the objects), uvicorn
(killed and started again on the same port), gpu workers (SIGKILLed mid-chunk and started again) and one cpu
worker running the reconciler; PostgreSQL holds the job store.

Short leases and reconcile intervals (`WORKER_ENV`) make a lost worker or message visible in about two seconds.
The processes are tests/farm_harness.py's; those of tests/api/farm_servers.py start moto, uvicorn and the scratch
database.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import httpx
from sqlalchemy import select

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "api"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "workers"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import farm_harness  # noqa: E402
from farm_harness import BIN, JobsOverHttp, Process, RedisProcess, free_port  # noqa: E402
from farm_servers import AWS_TEST_ENV, ApiServer, MotoServer, ScratchPostgres  # noqa: E402

BUCKET = "lens-faults"
PREFIX = "farm"
CHUNK_LEASE_S = 3.0
RECONCILE_INTERVAL_S = 0.5
RECONCILE_GRACE_S = 1.5
CHUNK_MAX_ATTEMPTS = 3
STAGE_LEASE_S = 6.0
NERF_CHECKPOINT_EVERY = 8
WORKER_ENV = {
    "LENS_STAGE_LEASE_S": str(STAGE_LEASE_S),
    "LENS_NERF_CHECKPOINT_EVERY": str(NERF_CHECKPOINT_EVERY),
    "LENS_CHUNK_LEASE_S": str(CHUNK_LEASE_S),
    "LENS_RECONCILE_INTERVAL_S": str(RECONCILE_INTERVAL_S),
    "LENS_RECONCILE_GRACE_S": str(RECONCILE_GRACE_S),
    "LENS_CHUNK_MAX_ATTEMPTS": str(CHUNK_MAX_ATTEMPTS),
    "LENS_RETRY_DELAY_S": "0.2",
    "LENS_DEPENDENCY_POLL_S": "0.5",
    "LENS_HEARTBEAT_INTERVAL_S": "1",
    "LENS_TORCH_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "LENS_CHUNK_HOOK": "faultinjection:chunk_hook",
    "PYTHONPATH": str(Path(__file__).resolve().parent),
}
"""Worker settings of the fault farm: a chunk whose worker is silent for 3 s (its lease, renewed every 0.75 s) is
handed on within 0.5 s more. The workers install this folder's fault injection (faultinjection.py) as their chunk
hook; it does nothing until a test arms `LENS_FAULT_INJECTION`. A stage whose worker is silent for 6 s (its lease)
is sent again, and NeRF-W training stores a resume checkpoint every 8 steps (about 15 s of the fast preset on the
toy world under load)."""
VIEW_WIDTH, VIEW_HEIGHT = 96, 72
"""Render size of the fault tests' views: about 0.1 s per view with the tiny NeRF-W, so a test can stop a
worker in the middle of a chunk."""


class S3Proxy(Process):
    """tcp_proxy.py in front of moto: the S3 endpoint the farm uses. Killing it is an S3 outage."""

    def __init__(self, workdir: Path, target_port: int) -> None:
        self.port = free_port()
        self.endpoint_url = f"http://127.0.0.1:{self.port}"
        argv = [sys.executable, str(Path(__file__).with_name("tcp_proxy.py")), str(self.port), str(target_port)]
        super().__init__("s3-proxy", argv, workdir / "s3-proxy.log", dict(os.environ), workdir)
        self.start()

    def start(self) -> None:
        super().start()
        self.wait_until(self.up, 20)

    def up(self) -> bool:
        try:
            return httpx.get(self.endpoint_url, timeout=1).status_code < 500
        except httpx.HTTPError:
            return False


class ApiProcess(Process):
    """The uvicorn process of an ApiServer, killed and started again on the same port."""

    def __init__(self, server: ApiServer) -> None:
        argv = [str(BIN / "uvicorn"), "--factory", "services.api.main:create_app", "--host", "127.0.0.1", "--port",
                str(server.port), "--log-level", "warning"]
        super().__init__("api", argv, server.log, server.env)
        self.server = server
        self.process = server.process

    def start(self) -> None:
        super().start()
        self.wait_until(self.server._up, 60)


class WorkerProcess(farm_harness.WorkerProcess):
    """`lens worker --queues queues` (solo pool: the task runs in this very process), not started yet."""

    def __init__(self, workdir: Path, env: dict[str, str], name: str, queues: str) -> None:
        super().__init__(workdir, env, name, ["worker", "--queues", queues])


@dataclass(frozen=True)
class Chunk:
    """A render ledger row."""

    index: int
    first_pose: int
    pose_count: int
    state: str
    attempts: int
    worker: str | None
    started_at: datetime | None
    heartbeat_at: datetime | None
    error_message: str | None


class FaultFarm(JobsOverHttp):
    """Every process of the farm, each one breakable; see the module docstring."""

    poll_s = 0.1

    def __init__(self, workdir: Path, gpu_workers: int = 2) -> None:
        super().__init__()
        self.workdir = workdir
        try:
            self.postgres = self.own(ScratchPostgres(), "drop")
            self.redis = self.own(RedisProcess(workdir))
            self.moto = self.own(MotoServer(workdir))
            self.moto.create_bucket(BUCKET)
            self.s3 = self.own(S3Proxy(workdir, self.moto.port))
            server = ApiServer(workdir, self.postgres.url, {
                "LENS_STORAGE_URL": f"s3://{BUCKET}/{PREFIX}",
                "LENS_S3_ENDPOINT_URL": self.s3.endpoint_url,
                "LENS_BROKER_URL": self.redis.url,
                "LENS_BROKER_KEY_PREFIX": "",
                "LENS_BROKER_TIMEOUT_S": "1",
            })
            self.api = self.own(ApiProcess(server))
            self.env = {**server.env, **WORKER_ENV}
            self.gpu = [WorkerProcess(workdir, self.env, f"gpu{i + 1}", "gpu") for i in range(gpu_workers)]
            self.cpu = WorkerProcess(workdir, self.env, "cpu1", "cpu")
            self.cleanups.append(self.stop_workers)
            for worker in (*self.gpu, self.cpu):
                worker.start()
            self.nerf_job = self.add_checkpoint()
            for worker in (*self.gpu, self.cpu):
                worker.wait_ready()
            self.open_client(server.base_url, server.create_key("faults"))
        except BaseException:
            self.stop()
            raise

    def stop_workers(self) -> None:
        """Ask every worker to stop at once (warm shutdown), then wait for each."""
        workers = [worker for worker in (*self.gpu, self.cpu) if worker.alive()]
        for worker in workers:
            worker.process.terminate()
        for worker in workers:
            worker.stop()

    def logs(self, tail: int = 3000) -> str:
        """The tail of every worker's log (for failure messages)."""
        return "\n".join(f"--- {w.name}\n{w.log.read_text(errors='replace')[-tail:]}" for w in (*self.gpu, self.cpu))

    def ensure_healthy(self) -> None:
        """Start again whatever a test left dead (Redis, the S3 proxy, the API, workers without faults)."""
        if not self.redis.alive():
            self.redis.start()
        if not self.s3.alive():
            self.s3.start()
        if not self.api.alive():
            self.api.start()
        for worker in (*self.gpu, self.cpu):  # faults a test armed name its own jobs, which have ended: harmless
            if not worker.alive():
                worker.start()
        for worker in (*self.gpu, self.cpu):
            worker.wait_ready()

    # ---- set-up ----------------------------------------------------------------------------------------------------
    def store(self, direct: bool = False):
        """The farm's object store (through the proxy, or `direct` to moto, which works during an outage)."""
        from services.storage.s3 import S3Store

        os.environ.update(AWS_TEST_ENV)
        return S3Store(BUCKET, PREFIX, endpoint_url=self.moto.endpoint_url if direct else self.s3.endpoint_url)

    def database(self):
        from services.db import Database

        return Database(self.postgres.url)

    def add_checkpoint(self) -> str:
        """A succeeded nerf_train job whose checkpoint (the tiny NeRF-W, 2 steps on a toy world) is in the store;
        its id. The toy world's poses are kept for render requests."""
        import torch
        from tiny_nerf import tiny_nerf_config

        from lens_core.datasets.toyworld import make_scene
        from lens_core.nerf.train import train_nerf
        from services.contracts import JobState
        from services.db import Job, JobStage
        from services.storage.keys import checkpoint_prefix
        from workers.files import upload_folder

        torch.set_num_threads(1)
        scene = make_scene("outdoor", n_train=4, n_test=1, width=16, height=12)
        self.poses = [pose.tolist() for pose in scene.poses[:4]]
        folder = self.workdir / "checkpoint"
        train_nerf(scene, tiny_nerf_config(), folder, device="cpu", progress=False)
        database = self.database()
        database.migrate()
        try:
            with database.session() as session:
                job = Job(kind="nerf_train", state=JobState.succeeded.value, request={}, request_hash="",
                          stages=[JobStage(position=0, name="nerf_train", state=JobState.succeeded.value)])
                session.add(job)
                session.flush()
                job_id = job.id
        finally:
            database.dispose()
        upload_folder(self.store(), folder, checkpoint_prefix(job_id), last=("checkpoint.json",))
        return job_id

    # ---- through the API ---------------------------------------------------------------------------------------
    def render_body(self, views: int, chunk_size: int, width: int = VIEW_WIDTH, height: int = VIEW_HEIGHT) -> dict:
        """A render job of `views` views (the 4 toy-world poses over and over) at `width` x `height`."""
        return {"kind": "render", "checkpoint": {"job_id": self.nerf_job},
                "poses": [self.poses[i % len(self.poses)] for i in range(views)],
                "resolution": {"width": width, "height": height}, "chunk_size": chunk_size}

    def details(self, job_id: str) -> str:
        return f"{self.chunks(job_id)}\n"

    # ---- straight from the stores ----------------------------------------------------------------------------------
    def chunks(self, job_id: str) -> list[Chunk]:
        from services.db import RenderChunk

        database = self.database()
        try:
            with database.session() as session:
                rows = session.scalars(select(RenderChunk).where(RenderChunk.job_id == job_id)
                                       .order_by(RenderChunk.index)).all()
                return [Chunk(r.index, r.first_pose, r.pose_count, r.state, r.attempts, r.worker, r.started_at,
                              r.heartbeat_at, r.error_message) for r in rows]
        finally:
            database.dispose()

    def keys(self, prefix: str) -> list[str]:
        """Every key under `prefix`, listed from moto itself (so it works while the proxy is down)."""
        return [info.key for info in self.store(direct=True).list(prefix)]

    def wait_until_views(self, job_id: str, at_least: int, timeout_s: float = 60) -> int:
        """Wait (reading moto directly, without the API) until the job has `at_least` views stored; how many."""
        deadline = time.monotonic() + timeout_s
        while (stored := len(self.keys(f"jobs/{job_id}/views/"))) < at_least:
            assert time.monotonic() < deadline, f"job {job_id}: {stored} views after {timeout_s} s\n{self.logs()}"
            time.sleep(0.05)
        return stored

    def wait_progress(self, job_id: str, at_least: int, timeout_s: float = 60) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            job = self.job(job_id)
            if job["progress"]["done"] >= at_least or job["state"] != "running" and job["state"] != "queued":
                return job
            time.sleep(0.05)
        raise AssertionError(f"job {job_id} below {at_least} views after {timeout_s} s\n{self.logs()}")


def check_dataset(farm: FaultFarm, job: dict, views: int, chunk_size: int) -> list[Chunk]:
    """A succeeded render job has every view exactly once: in the store, in the dataset manifest, in the job
    manifest (with the stored sizes), in the ledger (chunks tiling the poses, all succeeded) and in the progress."""
    from services.storage.keys import view_key

    job_id = job["id"]
    assert job["state"] == "succeeded", f"{job}\n{farm.logs()}"
    expected = [view_key(job_id, i) for i in range(views)]
    assert farm.keys(f"jobs/{job_id}/views/") == expected  # sorted by key: nothing missing, nothing extra
    store = farm.store(direct=True)
    dataset = json.loads(store.get_bytes(f"jobs/{job_id}/dataset.json"))
    assert [frame["key"] for frame in dataset["metadata"]["synthetic"]["frames"]] == expected
    listed = [item["key"] for item in dataset["objects"]]
    assert len(listed) == len(set(listed)) and [key for key in listed if "/views/" in key] == expected
    manifest = json.loads(store.get_bytes(f"jobs/{job_id}/manifest.json"))
    sizes = {item["key"]: item["size"] for item in manifest["objects"]}
    assert len(sizes) == len(manifest["objects"])  # each object once
    assert set(expected) | {f"jobs/{job_id}/dataset.json"} <= set(sizes)
    stored = {info.key: info.size for info in store.list(f"jobs/{job_id}/")}
    assert all(stored[key] == size for key, size in sizes.items())  # the manifest matches the store
    chunks = farm.chunks(job_id)
    # ceil(views / chunk_size) chunks tile [0, views) in order, every one succeeded.
    assert [(c.first_pose, c.pose_count) for c in chunks] == [
        (first, min(chunk_size, views - first)) for first in range(0, views, chunk_size)]
    assert {c.state for c in chunks} == {"succeeded"}
    assert job["progress"]["done"] == job["progress"]["total"] == views
    return chunks
