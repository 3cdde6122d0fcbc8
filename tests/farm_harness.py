"""The one test farm: `Farm(workdir, FarmOptions(...))` starts the processes its options name and stops them in
the reverse order (also as a context manager). Every farm of the suite is one set of options:

- the worker tests' compose farm (tests/workers/test_workers_farm.py, `COMPOSE_FARM`): private Redis, scratch
  PostgreSQL, moto, and the api, workers and trainer started from docker-compose.yml (tests/compose_launcher.py);
- the fault farm (tests/faults/faultfarm.py, `fault_farm_options`): private Redis (killed and started again), moto
  behind a TCP proxy (killed for an outage), a restartable uvicorn, gpu workers and a cpu worker running the
  reconciler with short leases, the fault-injection chunk hook installed, and a tiny NeRF-W checkpoint;
- the client, CLI and dashboard farm (tests/client/minifarm.py, `MINI_FARM`) and its idle twin (`IDLE_FARM`, no
  worker): SQLite, a local store, the machine's Redis db 13 under a key prefix of the farm's own;
- the security tests' API and cpu worker (tests/security/conftest.py).

Each process is a `Process` that can be SIGKILLed and started again with the same command (Redis, the S3 proxy,
uvicorn, `lens worker` / `lens trainer`, compose services). moto, the uvicorn command and the scratch database come
from tests/api/farm_servers.py; compose services from tests/compose_launcher.py, which builds them as `Process`es."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Literal, TypeVar

import httpx

if TYPE_CHECKING:
    from lens_core.datasets.toyworld import ToyWorldConfig

TESTS = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS / "api"))
sys.path.insert(0, str(TESTS))
sys.path.insert(0, str(TESTS / "workers"))

from farm_servers import (  # noqa: E402
    AWS_TEST_ENV,
    BIN,
    REPO_ROOT,
    ApiServer,
    MotoServer,
    ScratchPostgres,
    _stop,
    _wait,
    free_port,
)

__all__ = ["BIN", "CPU_WORKER", "FINISHED", "REPO_ROOT", "TRAINER", "Chunk", "ComposeServices", "Farm", "FarmOptions",
           "Process", "RedisProcess", "WorkerProcess", "WorkerSpec", "free_port", "gpu_workers", "micro_pipeline_body",
           "scene_archive"]

FINISHED = ("succeeded", "failed", "cancelled")
Owned = TypeVar("Owned")


class Process:
    """A subprocess that can be killed (SIGKILL) and started again with the same command; its log is appended."""

    def __init__(self, name: str, argv: list[str], log: Path, env: dict[str, str], cwd: Path = REPO_ROOT) -> None:
        self.name, self.argv, self.log, self.env, self.cwd = name, argv, log, env, cwd
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        with self.log.open("ab") as out:
            self.process = subprocess.Popen(self.argv, cwd=self.cwd, env=self.env, stdout=out, stderr=subprocess.STDOUT)

    @property
    def pid(self) -> int:
        return self.process.pid

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def kill(self) -> None:
        """SIGKILL: no clean-up, no acknowledgement, no goodbye."""
        if self.alive():
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(timeout=10)

    def stop(self, timeout_s: float = 10) -> None:
        """SIGTERM, then SIGKILL if the process has not exited after `timeout_s`."""
        if self.process is not None:
            _stop(self.process, timeout_s)

    def wait_until(self, condition: Callable[[], bool], timeout_s: float) -> None:
        """Return once `condition()` holds; RuntimeError with the log's tail if the process exits or time runs out."""
        _wait(condition, timeout_s, self.process, self.log, self.name)


class RedisProcess(Process):
    """redis-server on a free loopback port (kept on restarts), keeping nothing on disk: a restart forgets every
    message. Started, and answering PING, once constructed."""

    def __init__(self, workdir: Path) -> None:
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        argv = ["redis-server", "--bind", "127.0.0.1", "--port", str(self.port), "--save", "", "--appendonly", "no",
                "--dir", str(workdir)]
        super().__init__("redis", argv, workdir / f"redis-{self.port}.log", dict(os.environ), workdir)
        self.start()

    def start(self) -> None:
        super().start()
        self.wait_until(self.ping, 20)

    def client(self):
        import redis

        return redis.Redis(host="127.0.0.1", port=self.port, socket_connect_timeout=0.5)

    def ping(self) -> bool:
        import redis

        try:
            with self.client() as client:
                return client.ping()
        except redis.RedisError:
            return False


class WorkerProcess(Process):
    """`lens` `command` (`["worker", "--queues", "gpu"]`, `["trainer"]`) named `name`, with a cache folder of its
    own (like a separate host); ready once its heartbeat file exists. Not started until `start()`."""

    def __init__(self, workdir: Path, env: dict[str, str], name: str, command: list[str]) -> None:
        self.heartbeat = workdir / f"{name}.alive"
        argv = [str(BIN / "lens"), *command, "--name", f"{name}@%h", "--heartbeat-file", str(self.heartbeat)]
        env = {**env, "LENS_CACHE_DIR": str(workdir / f"{name}-cache")}
        super().__init__(name, argv, workdir / f"{name}.log", env)

    def start(self, extra_env: dict[str, str] | None = None) -> None:
        """Start (again), with `extra_env` added to the environment from now on."""
        self.heartbeat.unlink(missing_ok=True)
        if extra_env is not None:
            self.env = {**self.env, **extra_env}
        super().start()

    def wait_ready(self, timeout_s: float = 90) -> None:
        self.wait_until(self.heartbeat.is_file, timeout_s)

    def owns(self, ledger_worker: str | None) -> bool:
        """Whether the ledger's `worker` (`name@host/pid`) is this process."""
        return ledger_worker is not None and ledger_worker.startswith(f"{self.name}@") and \
            ledger_worker.endswith(f"/{self.pid}")


class S3Proxy(Process):
    """tests/faults/tcp_proxy.py in front of moto: the S3 endpoint the farm uses. Killing it is an S3 outage."""

    def __init__(self, workdir: Path, target_port: int) -> None:
        self.port = free_port()
        self.endpoint_url = f"http://127.0.0.1:{self.port}"
        argv = [sys.executable, str(TESTS / "faults" / "tcp_proxy.py"), str(self.port), str(target_port)]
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
    """The uvicorn process of a tests/api/farm_servers.py `ApiServer`, killed and started again on the same port."""

    def __init__(self, server: ApiServer) -> None:
        argv = [str(BIN / "uvicorn"), "--factory", "services.api.main:create_app", "--host", "127.0.0.1", "--port",
                str(server.port), "--log-level", "warning"]
        super().__init__("api", argv, server.log, server.env)
        self.server, self.port, self.base_url = server, server.port, server.base_url
        self.process = server.process

    def start(self) -> None:
        super().start()
        self.wait_until(self.server._up, 60)


@dataclass(frozen=True)
class WorkerSpec:
    """One worker process of a farm."""

    name: str
    """Its Celery name (`name@host`) and the stem of its log, heartbeat and cache folder."""
    command: tuple[str, ...]
    """The `lens` subcommand: ("worker", "--queues", "gpu"), ("trainer",) ..."""

    @property
    def queues(self) -> tuple[str, ...]:
        """The queues it consumes (`--queues`; the trainer: train)."""
        if "--queues" in self.command:
            return tuple(self.command[self.command.index("--queues") + 1].split(","))
        return ("train",) if self.command[:1] == ("trainer",) else ()


def gpu_workers(count: int, *others: WorkerSpec) -> tuple[WorkerSpec, ...]:
    """`count` gpu workers gpu1..gpuN, then `others`."""
    return (*(WorkerSpec(f"gpu{i + 1}", ("worker", "--queues", "gpu")) for i in range(count)), *others)


CPU_WORKER = WorkerSpec("cpu1", ("worker", "--queues", "cpu"))
"""The cpu worker: scene validation, virtual cameras, render planning and finalising, and the reconciler."""
TRAINER = WorkerSpec("trainer1", ("trainer",))
"""`lens trainer`: NeRF-W and CoordiNet training (queue train)."""
TEST_SPEED_ENV = {"LENS_RETRY_DELAY_S": "0.2", "LENS_DEPENDENCY_POLL_S": "0.5", "LENS_HEARTBEAT_INTERVAL_S": "1"}
"""Worker settings every farm starts from: retries after 0.2 s, dependencies polled every 0.5 s, a heartbeat file
touched every second (`wait_ready` sees a worker up within about a second)."""


@dataclass(frozen=True)
class ComposeServices:
    """docker-compose.yml services that stand for the farm's api and workers (tests/compose_launcher.py)."""

    services: tuple[str, ...]
    """Services to start (with the application services they depend on), in the compose file's order."""
    workers: tuple[str, ...]
    """Which of them are the farm's workers (`Farm.workers`, their logs in failure messages)."""
    profiles: tuple[str, ...] = ()
    """Compose profiles to enable (multi-gpu: the second gpu worker)."""


@dataclass(frozen=True)
class FarmOptions:
    """What one test farm runs; `Farm` starts it."""

    workers: tuple[WorkerSpec, ...] = ()
    """`lens worker` / `lens trainer` processes, started after the API and awaited (heartbeat) before the farm is
    up. Empty: nobody consumes the queues (jobs stay queued)."""
    redis: Literal["shared", "private"] = "shared"
    """shared: the machine's Redis (127.0.0.1:6379 db 13) under a key prefix of the farm's own, cleared at stop;
    private: a redis-server of the farm's own on a free port, keeping nothing on disk (`Farm.redis`, killable)."""
    database: Literal["sqlite", "postgres"] = "sqlite"
    """The job store: a SQLite file in the farm's folder, or a scratch PostgreSQL database dropped at stop."""
    storage: Literal["local", "s3", "s3-behind-proxy"] = "local"
    """The object store: the farm folder's storage/, moto's S3 server (bucket `bucket`, prefix `prefix`), or moto
    behind a TCP proxy (`Farm.s3`, killed for an outage; moto keeps the objects)."""
    bucket: str = "lens-farm"
    """S3 bucket (storage s3...)."""
    prefix: str = "farm"
    """Key prefix in the bucket (storage s3...)."""
    api_env: dict[str, str] = field(default_factory=dict)
    """LENS_* variables of the API over the harness's own (tests/api/farm_servers.py `ApiServer`); the workers
    start from the API's environment."""
    worker_env: dict[str, str] = field(default_factory=dict)
    """Variables the workers get over the API's environment and `TEST_SPEED_ENV`."""
    fault_hook: bool = False
    """Install tests/faults/faultinjection.py as the workers' chunk hook (LENS_CHUNK_HOOK); it does nothing until
    a test arms LENS_FAULT_INJECTION rules (`WorkerProcess.start(extra_env=...)`)."""
    checkpoint: bool = False
    """Store a tiny NeRF-W checkpoint (tests/workers/tiny_nerf.py, 2 steps on a 16x12 toy world) under a succeeded
    nerf_train job: `Farm.nerf_job`, its poses `Farm.poses` (for `render_body`)."""
    scene: ToyWorldConfig | None = None
    """A toy world (lens_core.datasets.toyworld) uploaded at start, `Farm.scene_id` (its validation is not awaited:
    with no cpu worker it stays pending)."""
    compose: ComposeServices | None = None
    """Start the api and workers as docker-compose.yml describes them instead of `workers` (the infrastructure,
    Redis, the database and moto, still comes from the options above)."""
    poll_s: float = 0.2
    """How often `wait_job` and the other waits read the job again, seconds."""
    view_size: tuple[int, int] = (96, 72)
    """Width and height of `render_body`'s views unless it is told otherwise (96 x 72: about 0.1 s per view with the
    tiny NeRF-W, so a fault test can stop a worker in the middle of a chunk)."""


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


class Farm:
    """The processes `options` name, started in order (database, Redis, moto and its proxy, the API, the workers),
    stopped last first by `stop()` (or on leaving a `with` block). Tests drive the API through `http` (an httpx
    client with the farm's key) or `client()` (a `LensClient`), and read the job store and object store directly."""

    def __init__(self, workdir: Path, options: FarmOptions) -> None:
        self.workdir, self.options = workdir, options
        self.cleanups: list[Callable[[], object]] = []
        self.workers: list[Process] = []
        self.redis: RedisProcess | None = None
        self.moto: MotoServer | None = None
        self.s3: S3Proxy | None = None
        self.scene_id: str | None = None
        try:
            self._start()
        except BaseException:
            self.stop()
            raise

    # ---- starting and stopping -----------------------------------------------------------------------------
    def _own(self, thing: Owned, stop_with: str = "stop") -> Owned:
        """`thing`, which `stop()` stops by calling its method `stop_with`."""
        self.cleanups.append(getattr(thing, stop_with))
        return thing

    def _start(self) -> None:
        options, workdir = self.options, self.workdir
        if options.database == "postgres":
            self.database_url = self._own(ScratchPostgres(), "drop").url
        else:
            self.database_url = f"sqlite:///{workdir / 'lens.db'}"
        env: dict[str, str] = {}
        if options.redis == "private":
            self.redis = self._own(RedisProcess(workdir))
            env["LENS_BROKER_URL"] = self.redis.url
        self.s3_endpoint_url: str | None = None
        if options.storage != "local":
            self.moto = self._own(MotoServer(workdir))
            self.s3_endpoint_url = self.moto.endpoint_url
            if options.storage == "s3-behind-proxy":
                self.s3 = self._own(S3Proxy(workdir, self.moto.port))
                self.s3_endpoint_url = self.s3.endpoint_url
            env.update({"LENS_STORAGE_URL": f"s3://{options.bucket}/{options.prefix}",
                        "LENS_S3_ENDPOINT_URL": self.s3_endpoint_url})
        if options.compose is not None:
            self._start_compose()
        else:
            if options.storage != "local":
                self.moto.create_bucket(options.bucket)
            server = ApiServer(workdir, self.database_url, {**env, **options.api_env})
            if options.redis == "shared":
                self.cleanups.append(server.clear_broker)
            self.api = self._own(ApiProcess(server))
            self.worker_env = {**server.env, **TEST_SPEED_ENV, **self._hook_env(), **options.worker_env}
            self.workers = [WorkerProcess(workdir, self.worker_env, spec.name, list(spec.command))
                            for spec in options.workers]
            self.cleanups.append(self.stop_workers)
            for worker in self.workers:
                worker.start()
        self.storage_url = self.api.env["LENS_STORAGE_URL"]
        if options.checkpoint:
            self.nerf_job = self.add_checkpoint()
        if options.compose is None:  # compose services are up once their health checks pass
            for worker in self.workers:
                worker.wait_ready()
        self.key = self.create_key("farm")
        self.http = self._own(httpx.Client(base_url=self.api.base_url, timeout=30,
                                           headers={"Authorization": f"Bearer {self.key}"}), "close")
        if options.scene is not None:
            self.scene_id = self._upload_toy_scene(options.scene)

    def _hook_env(self) -> dict[str, str]:
        if not self.options.fault_hook:
            return {}
        return {"LENS_CHUNK_HOOK": "faultinjection:chunk_hook", "PYTHONPATH": str(TESTS / "faults")}

    def _start_compose(self) -> None:
        from compose_launcher import ComposeLauncher, LocalEndpoints

        compose = self.options.compose
        overrides = {**TEST_SPEED_ENV, **self._hook_env(), **self.options.worker_env}
        launcher = ComposeLauncher(self.workdir, LocalEndpoints(self.redis.url, self.database_url,
                                                                self.moto.endpoint_url),
                                   overrides=overrides, profiles=compose.profiles)
        self.cleanups.append(launcher.stop)
        launcher.up(list(compose.services))
        self.api = launcher.service("api")
        expected = f"s3://{self.options.bucket}/{self.options.prefix}"
        assert self.api.env["LENS_STORAGE_URL"] == expected, f"compose LENS_STORAGE_URL is {self.api.env!r}"
        self.workers = [launcher.service(name) for name in compose.workers]

    def stop_workers(self) -> None:
        """Ask every worker to stop at once (warm shutdown), then wait for each."""
        workers = [worker for worker in self.workers if worker.alive()]
        for worker in workers:
            worker.process.terminate()
        for worker in workers:
            worker.stop()

    def stop(self) -> None:
        """Stop everything started, last first."""
        for cleanup in reversed(self.cleanups):
            cleanup()
        self.cleanups = []

    def __enter__(self) -> Farm:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def ensure_healthy(self) -> None:
        """Start again whatever a test left dead (Redis, the S3 proxy, the API, workers without faults)."""
        for process in (self.redis, self.s3, self.api):
            if isinstance(process, Process) and process.process is not None and not process.alive():
                process.start()
        for worker in self.workers:  # faults a test armed name its own jobs, which have ended: harmless
            if not worker.alive():
                worker.start()
        for worker in self.workers:
            worker.wait_ready()

    # ---- who is who ------------------------------------------------------------------------------------------
    @property
    def gpu(self) -> list[WorkerProcess]:
        """The workers consuming the gpu queue."""
        return [w for w, spec in zip(self.workers, self.options.workers, strict=False) if "gpu" in spec.queues]

    @property
    def cpu(self) -> WorkerProcess:
        """The first worker consuming the cpu queue (it runs the reconciler)."""
        return next(w for w, spec in zip(self.workers, self.options.workers, strict=False) if "cpu" in spec.queues)

    @property
    def url(self) -> str:
        return self.api.base_url

    @property
    def storage(self) -> Path:
        """The local object store's folder (storage local)."""
        return self.workdir / "storage"

    def logs(self, tail: int = 3000) -> str:
        """The tail of every worker's log (for failure messages)."""
        return "\n".join(f"--- {w.name}\n{w.log.read_text(errors='replace')[-tail:]}" for w in self.workers
                         if w.log.exists())

    # ---- clients -------------------------------------------------------------------------------------------------
    def create_key(self, name: str) -> str:
        """A fresh API key, created in the job store with the API's own LENS_SECRET_KEY."""
        from services.api.auth import create_key

        database = self.database()
        try:
            with database.session() as session:
                return create_key(session, self.api.env["LENS_SECRET_KEY"], name).token
        finally:
            database.dispose()

    def client(self, **kwargs):
        """A `LensClient` with the farm's key (3 attempts 0.1 s apart unless `retry=` says otherwise)."""
        from lens_client import LensClient, RetryPolicy

        return LensClient(self.url, self.key, retry=kwargs.pop("retry", RetryPolicy(attempts=3, backoff_s=0.1)),
                          **kwargs)

    def cli_env(self) -> dict[str, str]:
        """Environment for `lens farm` subprocesses: the URL and key through LENS_API_URL / LENS_API_KEY."""
        return {**os.environ, "LENS_API_URL": self.url, "LENS_API_KEY": self.key, "COLUMNS": "200"}

    def store(self, direct: bool = False):
        """The farm's object store (through the S3 proxy, or `direct` to moto, which works during an outage)."""
        from services.storage import open_store

        os.environ.update(AWS_TEST_ENV)
        endpoint = self.moto.endpoint_url if direct and self.moto is not None else self.s3_endpoint_url
        return open_store(self.storage_url, endpoint)

    def database(self):
        from services.db import Database

        return Database(self.database_url)

    # ---- set-up ----------------------------------------------------------------------------------------------------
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

    def _upload_toy_scene(self, config: ToyWorldConfig) -> str:
        from lens_core.datasets.toyworld import ToyWorld, write_scene

        folder = self.workdir / "toy-scene" / f"{config.preset}-world"
        write_scene(ToyWorld(config).scene(), folder, progress=False)
        with self.client() as client:
            return client.upload_scene(folder).id

    # ---- through the API ---------------------------------------------------------------------------------------
    def submit(self, body: dict) -> str:
        """POST /v1/jobs; the new job's id (the answer must be 202)."""
        response = self.http.post("/v1/jobs", json=body)
        assert response.status_code == 202, response.text
        return response.json()["id"]

    def job(self, job_id: str) -> dict:
        """GET /v1/jobs/{id} (the answer must be 200)."""
        response = self.http.get(f"/v1/jobs/{job_id}")
        assert response.status_code == 200, response.text
        return response.json()

    def wait_job(self, job_id: str, timeout_s: float) -> dict:
        """The job once it has finished; AssertionError with its render chunks and the workers' logs after
        `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            job = self.job(job_id)
            if job["state"] in FINISHED:
                return job
            time.sleep(self.options.poll_s)
        raise AssertionError(f"job {job_id} not finished after {timeout_s} s: {self.job(job_id)}\n"
                             f"{self.chunks(job_id)}\n{self.logs()}")

    def wait_progress(self, job_id: str, at_least: int, timeout_s: float = 60) -> dict:
        """The job once `at_least` views are done or it left queued/running."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            job = self.job(job_id)
            if job["progress"]["done"] >= at_least or job["state"] not in ("queued", "running"):
                return job
            time.sleep(0.05)
        raise AssertionError(f"job {job_id} below {at_least} views after {timeout_s} s\n{self.logs()}")

    def queued_job(self) -> str:
        """A nerf_train job of the farm's toy scene (with no worker it stays queued); its id."""
        with self.client() as client:
            return client.create_job({"kind": "nerf_train", "scene_id": self.scene_id, "preset": "small"}).id

    def render_body(self, views: int, chunk_size: int, width: int | None = None, height: int | None = None) -> dict:
        """A render job of `views` views of the farm's checkpoint (its 4 poses over and over), `view_size` unless
        `width` and `height` are given."""
        default_width, default_height = self.options.view_size
        width, height = width or default_width, height or default_height
        return {"kind": "render", "checkpoint": {"job_id": self.nerf_job},
                "poses": [self.poses[i % len(self.poses)] for i in range(views)],
                "resolution": {"width": width, "height": height}, "chunk_size": chunk_size}

    def upload_scene(self, archive: bytes, name: str) -> str:
        """POST /v1/scenes with a zip archive; the scene's id."""
        response = self.http.post("/v1/scenes", files={"archive": (f"{name}.zip", archive, "application/zip")})
        assert response.status_code == 201, response.text
        return response.json()["id"]

    def wait_scene(self, scene_id: str, timeout_s: float = 60) -> dict:
        """The scene once its validation is no longer pending."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            scene = self.http.get(f"/v1/scenes/{scene_id}").json()
            if scene["validation"]["status"] != "pending":
                return scene
            time.sleep(self.options.poll_s)
        raise AssertionError(f"scene {scene_id} still pending after {timeout_s} s\n{self.logs()}")

    # ---- straight from the stores ----------------------------------------------------------------------------------
    def chunks(self, job_id: str) -> list[Chunk]:
        """The job's render ledger, by index."""
        from sqlalchemy import select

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
        """Every key under `prefix`, sorted, listed from the store itself (moto directly: works during an outage)."""
        return [info.key for info in self.store(direct=True).list(prefix)]

    def wait_until_views(self, job_id: str, at_least: int, timeout_s: float = 60) -> int:
        """Wait (reading the store, without the API) until the job has `at_least` views stored; how many."""
        deadline = time.monotonic() + timeout_s
        while (stored := len(self.keys(f"jobs/{job_id}/views/"))) < at_least:
            assert time.monotonic() < deadline, f"job {job_id}: {stored} views after {timeout_s} s\n{self.logs()}"
            time.sleep(0.05)
        return stored


def scene_archive(folder: Path) -> bytes:
    """A zip of every file under `folder`."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                archive.write(path, path.relative_to(folder).as_posix())
    return buffer.getvalue()


def micro_pipeline_body(scene_id: str, nerf_steps: int, views: int, size: tuple[int, int], chunk_size: int) -> dict:
    """A micro `pipeline` job: `nerf_steps` NeRF-W steps (small preset), `views` virtual cameras on an r_v = 8
    density grid, renders of `size` (width, height) in chunks of `chunk_size`, one epoch of a MobileNet CoordiNet."""
    return {
        "kind": "pipeline",
        "scene_id": scene_id,
        "nerf": {"preset": "small", "steps": nerf_steps},
        "poses": {
            "parameters": {"grid": "2d", "r_v": 8, "t_sigma": 20.0, "d_max_m": 8.0, "d_sigma_m": 1.0,
                           "e_max_m": 1.0, "theta_deg": 15.0},
            "n": views,
            "seed": 0,
        },
        "render": {"resolution": {"width": size[0], "height": size[1]}, "chunk_size": chunk_size},
        "regressor": {"backbone": "mobilenet_v3_small", "epochs": 1, "batch_size": 8},
    }
