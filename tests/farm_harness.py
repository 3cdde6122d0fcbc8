"""What the test farms share (tests/workers/farm.py's `ComposeFarm`, tests/faults/faultfarm.py's `FaultFarm`,
tests/client/minifarm.py's `MiniFarm` and the services of tests/compose_launcher.py): named subprocesses that can be
killed and started again (Redis, `lens worker` / `lens trainer`, compose services), processes stopped in the
reverse order they were started, and the job API as the tests drive it over an authorised httpx client. moto,
uvicorn and the scratch database come from tests/api/farm_servers.py."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent / "api"))

from farm_servers import BIN, REPO_ROOT, _stop, _wait, free_port  # noqa: E402

__all__ = ["BIN", "FINISHED", "REPO_ROOT", "Harness", "JobsOverHttp", "Process", "RedisProcess", "WorkerProcess",
           "free_port"]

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


class Harness:
    """Owns what a test farm started: each `cleanups` entry stops one thing; `stop()` runs them last first."""

    def __init__(self) -> None:
        self.cleanups: list[Callable[[], object]] = []

    def own(self, thing: Owned, stop_with: str = "stop") -> Owned:
        """`thing`, which `stop()` stops by calling its method `stop_with`."""
        self.cleanups.append(getattr(thing, stop_with))
        return thing

    def stop(self) -> None:
        for cleanup in reversed(self.cleanups):
            cleanup()
        self.cleanups = []

    def logs(self) -> str:
        """The tail of the farm's process logs, for failure messages."""
        return ""


class JobsOverHttp(Harness):
    """A farm whose API the tests call through `self.client` (an httpx.Client with the farm's API key)."""

    client: httpx.Client
    poll_s = 0.2
    """How often `wait_job` reads the job again, seconds."""

    def open_client(self, base_url: str, key: str) -> None:
        """The authorised client, closed by `stop()`."""
        self.client = httpx.Client(base_url=base_url, timeout=30, headers={"Authorization": f"Bearer {key}"})
        self.cleanups.append(self.client.close)

    def submit(self, body: dict) -> str:
        """POST /v1/jobs; the new job's id (the answer must be 202)."""
        response = self.client.post("/v1/jobs", json=body)
        assert response.status_code == 202, response.text
        return response.json()["id"]

    def job(self, job_id: str) -> dict:
        """GET /v1/jobs/{id} (the answer must be 200)."""
        response = self.client.get(f"/v1/jobs/{job_id}")
        assert response.status_code == 200, response.text
        return response.json()

    def wait_job(self, job_id: str, timeout_s: float) -> dict:
        """The job once it has finished; AssertionError with the farm's logs after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            job = self.job(job_id)
            if job["state"] in FINISHED:
                return job
            time.sleep(self.poll_s)
        raise AssertionError(f"job {job_id} not finished after {timeout_s} s: {self.job(job_id)}\n"
                             f"{self.details(job_id)}{self.logs()}")

    def details(self, job_id: str) -> str:
        """More about an unfinished job for the failure message (e.g. its render chunks); empty by default."""
        return ""
