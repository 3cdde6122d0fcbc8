"""Real processes for the API and storage tests: uvicorn serving the app, moto's S3 server, a scratch PostgreSQL
database. Each helper stops (or drops) what it started."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx

REPO_ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
POSTGRES_ADMIN_URL = "postgresql://postgres@127.0.0.1:5432/test"
REDIS_TEST_DB = 13
TEST_SECRET = "lens-api-tests-secret-0123456789abcdef"
TEST_OWNER = "api-tests"
"""The owner of the API tests' pool keys (a test adds keys of this owner to see the same scenes and jobs)."""
AWS_TEST_ENV = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _wait(condition, timeout_s: float, process: subprocess.Popen, log: Path, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"{what} exited with {process.returncode}:\n{log.read_text()[-4000:]}")
        if condition():
            return
        time.sleep(0.05)
    raise RuntimeError(f"{what} did not come up in {timeout_s} s:\n{log.read_text()[-4000:]}")


def _stop(process: subprocess.Popen, timeout_s: float = 10) -> None:
    """SIGTERM, then SIGKILL if the process has not exited after `timeout_s`."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)


class MotoServer:
    """moto's S3 server on a free loopback port."""

    def __init__(self, workdir: Path) -> None:
        self.port = free_port()
        self.endpoint_url = f"http://127.0.0.1:{self.port}"
        self.log = workdir / f"moto-{self.port}.log"
        with self.log.open("wb") as out:
            self.process = subprocess.Popen(
                [str(BIN / "moto_server"), "-H", "127.0.0.1", "-p", str(self.port)],
                stdout=out,
                stderr=subprocess.STDOUT,
                env={**os.environ, **AWS_TEST_ENV},
            )
        _wait(self._up, 30, self.process, self.log, "moto_server")

    def _up(self) -> bool:
        try:
            return httpx.get(self.endpoint_url, timeout=1).status_code < 500
        except httpx.HTTPError:
            return False

    def create_bucket(self, name: str) -> None:
        import boto3

        client = boto3.client("s3", endpoint_url=self.endpoint_url, region_name="us-east-1", **_aws_keys())
        client.create_bucket(Bucket=name)

    def stop(self) -> None:
        _stop(self.process)


def _aws_keys() -> dict[str, str]:
    return {
        "aws_access_key_id": AWS_TEST_ENV["AWS_ACCESS_KEY_ID"],
        "aws_secret_access_key": AWS_TEST_ENV["AWS_SECRET_ACCESS_KEY"],
    }


class ScratchPostgres:
    """A fresh database on the machine's PostgreSQL, dropped by `drop()`."""

    def __init__(self) -> None:
        import psycopg

        self.name = f"lens_test_{uuid.uuid4().hex[:12]}"
        with psycopg.connect(POSTGRES_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{self.name}"')
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:5432/{self.name}"

    def drop(self) -> None:
        import psycopg

        with psycopg.connect(POSTGRES_ADMIN_URL, autocommit=True) as conn:
            conn.execute(f'DROP DATABASE IF EXISTS "{self.name}" WITH (FORCE)')


def small_limits() -> dict[str, str]:
    """Small limits so the tests can cross each one with small bodies."""
    return {
        "LENS_MAX_REQUEST_BYTES": str(64 * 1024),
        "LENS_MAX_UPLOAD_BYTES": str(2 * 1024**2),
        "LENS_MAX_ARCHIVE_MEMBERS": "50",
        "LENS_MAX_ARCHIVE_UNCOMPRESSED_BYTES": str(8 * 1024**2),
        "LENS_MAX_IMAGE_PIXELS": "400000",
        "LENS_MAX_POSES": "100",
        "LENS_MAX_RESOLUTION": "1024",
    }


class ApiServer:
    """`uvicorn --factory services.api.main:create_app` in a subprocess, configured by LENS_* variables."""

    def __init__(self, workdir: Path, database_url: str, env: dict[str, str] | None = None, workers: int = 1) -> None:
        self.workdir = workdir
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.database_url = database_url
        self.broker_key_prefix = f"lens-test-{uuid.uuid4().hex[:8]}:"
        self.env = {
            **os.environ,
            **AWS_TEST_ENV,
            "LENS_ENV": "development",
            "LENS_DATA_DIR": str(workdir),
            "LENS_DATABASE_URL": database_url,
            "LENS_STORAGE_URL": (workdir / "storage").as_uri(),
            "LENS_BROKER_URL": f"redis://127.0.0.1:6379/{REDIS_TEST_DB}",
            "LENS_BROKER_KEY_PREFIX": self.broker_key_prefix,
            "LENS_SECRET_KEY": TEST_SECRET,
            **small_limits(),
            **(env or {}),
        }
        self.log = workdir / f"uvicorn-{self.port}.log"
        command = [
            str(BIN / "uvicorn"),
            "--factory",
            "services.api.main:create_app",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--log-level",
            "warning",
            "--workers",
            str(workers),
        ]
        with self.log.open("wb") as out:
            self.process = subprocess.Popen(command, cwd=REPO_ROOT, env=self.env, stdout=out, stderr=subprocess.STDOUT)
        _wait(self._up, 60, self.process, self.log, "uvicorn")

    def _up(self) -> bool:
        try:
            return httpx.get(f"{self.base_url}/healthz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    def create_key(self, name: str = "test", owner: str | None = None, role: str = "user") -> str:
        """A fresh API key for `owner` (default: an owner named like the key) with `role`, created through the same
        job store the server uses."""
        from services.api.auth import create_key
        from services.db import Database

        db = Database(self.database_url)
        try:
            with db.session() as session:
                return create_key(session, TEST_SECRET, name, owner, role).token
        finally:
            db.dispose()

    def stop(self) -> None:
        _stop(self.process)

    def clear_broker(self) -> None:
        """Delete the Redis keys this server's tasks went to."""
        import redis

        client = redis.Redis(host="127.0.0.1", port=6379, db=REDIS_TEST_DB)
        for key in client.scan_iter(match=f"{self.broker_key_prefix}*"):
            client.delete(key)
        client.close()
