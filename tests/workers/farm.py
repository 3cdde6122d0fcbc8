"""The whole farm as real processes for the worker tests: Redis on its own port, moto's S3 server, uvicorn serving
the API, and `lens worker` / `lens trainer` subprocesses. Reuses the API tests' helpers (tests/api/farm_servers.py);
everything started here is stopped by `Farm.stop`."""

from __future__ import annotations

import io
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "api"))

from farm_servers import BIN, REPO_ROOT, ApiServer, MotoServer, _stop, _wait, free_port  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compose_launcher import ComposeLauncher, LocalEndpoints  # noqa: E402
from farm_servers import ScratchPostgres  # noqa: E402

BUCKET = "lens-farm"
PREFIX = "farm"


class RedisServer:
    """redis-server on a free loopback port, keeping nothing on disk."""

    def __init__(self, workdir: Path) -> None:
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.log = workdir / f"redis-{self.port}.log"
        command = ["redis-server", "--bind", "127.0.0.1", "--port", str(self.port), "--save", "", "--appendonly",
                   "no", "--dir", str(workdir)]
        with self.log.open("wb") as out:
            self.process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT)
        _wait(self._up, 20, self.process, self.log, "redis-server")

    def _up(self) -> bool:
        import redis

        try:
            return redis.Redis(host="127.0.0.1", port=self.port, socket_connect_timeout=0.5).ping()
        except redis.RedisError:
            return False

    def stop(self) -> None:
        _stop(self.process)


class WorkerProcess:
    """`lens worker` (or `lens trainer`) in a subprocess; up once its heartbeat file exists."""

    def __init__(self, workdir: Path, env: dict[str, str], name: str, command: list[str]) -> None:
        self.name = name
        self.heartbeat = workdir / f"{name}.alive"
        self.log = workdir / f"{name}.log"
        env = {**env, "LENS_CACHE_DIR": str(workdir / f"{name}-cache")}  # one cache per worker, like separate hosts
        argv = [str(BIN / "lens"), *command, "--name", f"{name}@%h", "--heartbeat-file", str(self.heartbeat)]
        with self.log.open("wb") as out:
            self.process = subprocess.Popen(argv, cwd=REPO_ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)

    def wait_ready(self, timeout_s: float = 90) -> None:
        _wait(self.heartbeat.is_file, timeout_s, self.process, self.log, self.name)

    def stop(self) -> None:
        _stop(self.process)


class Farm:
    """Redis, moto, the API over SQLite and `gpu_workers` gpu workers, one cpu worker, one trainer."""

    def __init__(self, workdir: Path, gpu_workers: int = 2, worker_env: dict[str, str] | None = None) -> None:
        self.workdir = workdir
        self.cleanups = []
        try:
            self.redis = RedisServer(workdir)
            self.cleanups.append(self.redis.stop)
            self.moto = MotoServer(workdir)
            self.cleanups.append(self.moto.stop)
            self.moto.create_bucket(BUCKET)
            self.database_url = f"sqlite:///{workdir / 'lens.db'}"
            self.api = ApiServer(workdir, self.database_url, {
                "LENS_STORAGE_URL": f"s3://{BUCKET}/{PREFIX}",
                "LENS_S3_ENDPOINT_URL": self.moto.endpoint_url,
                "LENS_BROKER_URL": self.redis.url,
            })
            self.cleanups.append(self.api.stop)
            env = {**self.api.env, "LENS_RETRY_DELAY_S": "0.2", "LENS_DEPENDENCY_POLL_S": "0.5",
                   "LENS_HEARTBEAT_INTERVAL_S": "1", **(worker_env or {})}
            self.workers = [WorkerProcess(workdir, env, f"gpu{i + 1}", ["worker", "--queues", "gpu"])
                            for i in range(gpu_workers)]
            self.workers.append(WorkerProcess(workdir, env, "cpu1", ["worker", "--queues", "cpu"]))
            self.workers.append(WorkerProcess(workdir, env, "trainer1", ["trainer"]))
            self.cleanups.extend(worker.stop for worker in self.workers)
            for worker in self.workers:
                worker.wait_ready()
            self.client = httpx.Client(base_url=self.api.base_url, timeout=30,
                                       headers={"Authorization": f"Bearer {self.api.create_key('workers')}"})
            self.cleanups.append(self.client.close)
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        for cleanup in reversed(self.cleanups):
            cleanup()
        self.cleanups = []

    def logs(self) -> str:
        """The tail of every worker's log (for failure messages)."""
        return "\n".join(f"--- {w.name}\n{w.log.read_text(errors='replace')[-3000:]}" for w in self.workers)

    # ---- through the API ---------------------------------------------------------------------------------------
    def upload_scene(self, archive: bytes, name: str) -> str:
        response = self.client.post("/v1/scenes", files={"archive": (f"{name}.zip", archive, "application/zip")})
        assert response.status_code == 201, response.text
        return response.json()["id"]

    def wait_scene(self, scene_id: str, timeout_s: float = 60) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            scene = self.client.get(f"/v1/scenes/{scene_id}").json()
            if scene["validation"]["status"] != "pending":
                return scene
            time.sleep(0.2)
        raise AssertionError(f"scene {scene_id} still pending after {timeout_s} s\n{self.logs()}")

    def submit(self, body: dict) -> str:
        response = self.client.post("/v1/jobs", json=body)
        assert response.status_code == 202, response.text
        return response.json()["id"]

    def job(self, job_id: str) -> dict:
        return self.client.get(f"/v1/jobs/{job_id}").json()

    def wait_job(self, job_id: str, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            job = self.job(job_id)
            if job["state"] in ("succeeded", "failed", "cancelled"):
                return job
            time.sleep(0.2)
        raise AssertionError(f"job {job_id} not finished after {timeout_s} s: {self.job(job_id)}\n{self.logs()}")

    # ---- straight from the stores ----------------------------------------------------------------------------------
    def s3_keys(self, prefix: str) -> list[str]:
        """Every key under `prefix` (relative to the farm's store prefix), listed by boto3 over HTTP."""
        import boto3

        client = boto3.client("s3", endpoint_url=self.moto.endpoint_url, region_name="us-east-1",
                              aws_access_key_id="testing", aws_secret_access_key="testing")
        keys = []
        for page in client.get_paginator("list_objects_v2").paginate(Bucket=BUCKET, Prefix=f"{PREFIX}/{prefix}"):
            keys.extend(item["Key"][len(PREFIX) + 1:] for item in page.get("Contents", []))
        return keys

    def store(self):
        from services.storage import open_store

        os.environ.update({k: v for k, v in self.api.env.items() if k.startswith("AWS_")})
        return open_store(f"s3://{BUCKET}/{PREFIX}", self.moto.endpoint_url)

    def database(self):
        from services.db import Database

        return Database(self.database_url)


class ComposeFarm(Farm):
    """The same farm with its application processes started from docker-compose.yml (tests/compose_launcher.py):
    the one-shot create-bucket job, the api, gpu-worker-0 and gpu-worker-1 (profile multi-gpu), cpu-worker and
    trainer, each with its compose command and environment, on a test-owned Redis, a scratch PostgreSQL database
    (the compose file's postgres) and moto (its seaweedfs). `worker_env` adds test-speed knobs to every service."""

    GPU_WORKERS = ("gpu-worker-0", "gpu-worker-1")
    SERVICES = ("create-bucket", "api", *GPU_WORKERS, "cpu-worker", "trainer")

    def __init__(self, workdir: Path, worker_env: dict[str, str] | None = None) -> None:
        self.workdir = workdir
        self.cleanups = []
        try:
            self.redis = RedisServer(workdir)
            self.cleanups.append(self.redis.stop)
            self.moto = MotoServer(workdir)
            self.cleanups.append(self.moto.stop)
            self.postgres = ScratchPostgres()
            self.cleanups.append(self.postgres.drop)
            self.database_url = self.postgres.url
            overrides = {"LENS_RETRY_DELAY_S": "0.2", "LENS_DEPENDENCY_POLL_S": "0.5",
                         "LENS_HEARTBEAT_INTERVAL_S": "1", **(worker_env or {})}
            self.launcher = ComposeLauncher(
                workdir, LocalEndpoints(self.redis.url, self.database_url, self.moto.endpoint_url),
                overrides=overrides, profiles=("multi-gpu",))
            self.cleanups.append(self.launcher.stop)
            self.launcher.up(list(self.SERVICES))
            self.api = self.launcher.service("api")
            storage_url = self.api.env["LENS_STORAGE_URL"]
            assert storage_url == f"s3://{BUCKET}/{PREFIX}", f"compose LENS_STORAGE_URL is {storage_url!r}"
            self.workers = [self.launcher.service(name) for name in (*self.GPU_WORKERS, "cpu-worker", "trainer")]
            self.client = httpx.Client(base_url=self.api.base_url, timeout=30,
                                       headers={"Authorization": f"Bearer {self.create_key('workers')}"})
            self.cleanups.append(self.client.close)
        except BaseException:
            self.stop()
            raise

    def create_key(self, name: str) -> str:
        """A fresh API key, created in the job store with the API's own LENS_SECRET_KEY."""
        from services.api.auth import create_key

        database = self.database()
        try:
            with database.session() as session:
                return create_key(session, self.api.env["LENS_SECRET_KEY"], name).token
        finally:
            database.dispose()


def scene_archive(folder: Path) -> bytes:
    """A zip of every file under `folder`."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                archive.write(path, path.relative_to(folder).as_posix())
    return buffer.getvalue()
