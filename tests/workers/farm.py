"""The whole farm as real processes for the worker tests: Redis on its own port, moto's S3 server, the API and
`lens worker` / `lens trainer` subprocesses, either as this module starts them (`Farm`) or as docker-compose.yml
describes them (`ComposeFarm`). The processes are tests/farm_harness.py's and tests/api/farm_servers.py's;
everything started here is stopped by `stop()`."""

from __future__ import annotations

import io
import os
import sys
import time
import zipfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "api"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compose_launcher import ComposeLauncher, LocalEndpoints  # noqa: E402
from farm_harness import JobsOverHttp, RedisProcess, WorkerProcess  # noqa: E402
from farm_servers import ApiServer, MotoServer, ScratchPostgres  # noqa: E402

BUCKET = "lens-farm"
PREFIX = "farm"


class Farm(JobsOverHttp):
    """Redis, moto, the API over SQLite and `gpu_workers` gpu workers, one cpu worker, one trainer."""

    def __init__(self, workdir: Path, gpu_workers: int = 2, worker_env: dict[str, str] | None = None) -> None:
        super().__init__()
        self.workdir = workdir
        try:
            self.redis = self.own(RedisProcess(workdir))
            self.moto = self.own(MotoServer(workdir))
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
                worker.start()
            for worker in self.workers:
                worker.wait_ready()
            self.open_client(self.api.base_url, self.api.create_key("workers"))
        except BaseException:
            self.stop()
            raise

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
        JobsOverHttp.__init__(self)
        self.workdir = workdir
        try:
            self.redis = self.own(RedisProcess(workdir))
            self.moto = self.own(MotoServer(workdir))
            self.postgres = self.own(ScratchPostgres(), "drop")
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
            self.open_client(self.api.base_url, self.create_key("workers"))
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
