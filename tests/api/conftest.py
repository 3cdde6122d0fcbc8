"""Fixtures of the API tests: real uvicorn servers over SQLite and PostgreSQL, moto for S3, Redis db 13."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import redis

# The helper modules beside this file (farm_servers, scene_archives), whatever pytest's import mode.
sys.path.insert(0, str(Path(__file__).resolve().parent))

from farm_servers import REDIS_TEST_DB, TEST_OWNER, ApiServer, MotoServer, ScratchPostgres, free_port  # noqa: E402
from regressor_model import regressor_model  # noqa: E402, F401  (a pytest fixture, found by name)


class ServerPool:
    """Starts each kind of server once per session, on first use, and stops them all at the end."""

    def __init__(self, workdir) -> None:
        self.workdir = workdir
        self.servers: dict[str, ApiServer] = {}
        self.keys: dict[str, str] = {}
        self.cleanups = []

    def get(self, kind: str) -> ApiServer:
        if kind not in self.servers:
            folder = self.workdir / kind
            folder.mkdir()
            self.servers[kind] = getattr(self, f"_start_{kind}")(folder)
            self.keys[kind] = self.servers[kind].create_key(f"{kind}-tests", owner=TEST_OWNER)
        return self.servers[kind]

    def _start_sqlite(self, folder) -> ApiServer:
        return ApiServer(folder, f"sqlite:///{folder / 'lens.db'}")

    def _start_postgresql(self, folder) -> ApiServer:
        database = ScratchPostgres()
        self.cleanups.append(database.drop)
        return ApiServer(folder, database.url)

    def _start_s3(self, folder) -> ApiServer:
        moto = MotoServer(folder)
        self.cleanups.append(moto.stop)
        moto.create_bucket("lens-farm")
        return ApiServer(
            folder,
            f"sqlite:///{folder / 'lens.db'}",
            {"LENS_STORAGE_URL": "s3://lens-farm/farm", "LENS_S3_ENDPOINT_URL": moto.endpoint_url},
        )

    def _start_long_key_cache(self, folder) -> ApiServer:
        # Confirmed keys are trusted for 5 minutes: far longer than any test, so what the cache serves shows.
        return ApiServer(folder, f"sqlite:///{folder / 'lens.db'}", {"LENS_API_KEY_CACHE_S": "300"})

    def _start_no_broker(self, folder) -> ApiServer:
        # Nothing listens on this port: every send to the broker fails.
        return ApiServer(
            folder,
            f"sqlite:///{folder / 'lens.db'}",
            {"LENS_BROKER_URL": f"redis://127.0.0.1:{free_port()}/0", "LENS_BROKER_TIMEOUT_S": "0.3"},
        )

    def close(self) -> None:
        for server in self.servers.values():
            server.stop()
            server.clear_broker()
        for cleanup in reversed(self.cleanups):
            cleanup()


@pytest.fixture(scope="session")
def server_pool(tmp_path_factory) -> Iterator[ServerPool]:
    pool = ServerPool(tmp_path_factory.mktemp("api"))
    yield pool
    pool.close()


class Api:
    """A running server and an authorised client for it."""

    def __init__(self, server: ApiServer, key: str) -> None:
        self.server = server
        self.key = key
        self.client = httpx.Client(base_url=server.base_url, headers={"Authorization": f"Bearer {key}"}, timeout=30)
        self.anonymous = httpx.Client(base_url=server.base_url, timeout=30)

    def close(self) -> None:
        self.client.close()
        self.anonymous.close()


def _api(pool: ServerPool, kind: str) -> Iterator[Api]:
    server = pool.get(kind)
    api = Api(server, pool.keys[kind])
    yield api
    api.close()


@pytest.fixture(scope="session", params=["sqlite", "postgresql"])
def api(request, server_pool) -> Iterator[Api]:
    """The API over each job store backend (main flows run on both)."""
    yield from _api(server_pool, request.param)


@pytest.fixture(scope="session")
def sqlite_api(server_pool) -> Iterator[Api]:
    """The API over SQLite (edge cases that do not depend on the backend)."""
    yield from _api(server_pool, "sqlite")


@pytest.fixture(scope="session")
def s3_api(server_pool) -> Iterator[Api]:
    """The API storing objects in moto's S3 server over HTTP."""
    yield from _api(server_pool, "s3")


@pytest.fixture(scope="session")
def long_key_cache_api(server_pool) -> Iterator[Api]:
    """The API over SQLite trusting a confirmed key for 300 s (LENS_API_KEY_CACHE_S)."""
    yield from _api(server_pool, "long_key_cache")


@pytest.fixture(scope="session")
def no_broker_api(server_pool) -> Iterator[Api]:
    """The API with an unreachable broker."""
    yield from _api(server_pool, "no_broker")


@pytest.fixture
def broker(api) -> Iterator[redis.Redis]:
    """Redis db 13 with this server's key prefix cleared before and after the test."""
    client = redis.Redis(host="127.0.0.1", port=6379, db=REDIS_TEST_DB)

    def clear() -> None:
        for key in client.scan_iter(match=f"{api.server.broker_key_prefix}*"):
            client.delete(key)

    clear()
    yield client
    clear()
    client.close()
