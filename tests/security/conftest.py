"""The security tests' API: uvicorn over SQLite and a local store (Redis db 13 under its own key prefix), and
one cpu worker that validates uploaded scenes, as real processes started once per session."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "api"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "faults"))

from farm_servers import ApiServer  # noqa: E402
from faultfarm import WorkerProcess  # noqa: E402


@dataclass
class SecureApi:
    """A running API, a key for it and a client that sends the key; `worker` validates scenes."""

    server: ApiServer
    worker: WorkerProcess
    key: str
    client: httpx.Client
    anonymous: httpx.Client


@pytest.fixture(scope="session")
def secure_api(tmp_path_factory) -> Iterator[SecureApi]:
    folder = tmp_path_factory.mktemp("security")
    server = ApiServer(folder, f"sqlite:///{folder / 'lens.db'}")
    worker = WorkerProcess(folder, {**server.env, "LENS_TORCH_THREADS": "1"}, "cpu1", "cpu")
    try:
        worker.start()
        worker.wait_ready()
        key = server.create_key("security")
        client = httpx.Client(base_url=server.base_url, headers={"Authorization": f"Bearer {key}"}, timeout=30)
        anonymous = httpx.Client(base_url=server.base_url, timeout=30)
        yield SecureApi(server, worker, key, client, anonymous)
        client.close()
        anonymous.close()
    finally:
        worker.stop()
        server.stop()
        server.clear_broker()
