"""The security tests' API: uvicorn over SQLite and a local store (Redis db 13 under its own key prefix), and
one cpu worker that validates uploaded scenes, as real processes started once per session (tests/farm_harness.py's
`Farm`)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from farm_harness import CPU_WORKER, Farm, FarmOptions, WorkerProcess  # noqa: E402
from farm_servers import ApiServer  # noqa: E402


@dataclass
class SecureApi:
    """A running API, a key for it and a client that sends the key; `worker` validates scenes."""

    server: ApiServer
    worker: WorkerProcess
    key: str
    client: httpx.Client
    anonymous: httpx.Client


SECURITY_FARM = FarmOptions(workers=(CPU_WORKER,), worker_env={"LENS_TORCH_THREADS": "1"})
"""tests/farm_harness.py's farm with the API and one cpu worker (scene validation)."""


@pytest.fixture(scope="session")
def secure_api(tmp_path_factory) -> Iterator[SecureApi]:
    with Farm(tmp_path_factory.mktemp("security"), SECURITY_FARM) as farm, \
            httpx.Client(base_url=farm.url, timeout=30) as anonymous:
        yield SecureApi(farm.api.server, farm.cpu, farm.key, farm.http, anonymous)
