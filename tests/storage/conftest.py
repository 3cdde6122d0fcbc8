"""Fixtures of the object storage tests: a LocalStore folder and moto's S3 server over HTTP."""

from __future__ import annotations

import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

# The process helpers live beside the API tests; both suites start moto the same way.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "api"))

from farm_servers import AWS_TEST_ENV, MotoServer  # noqa: E402


@pytest.fixture(scope="session")
def moto(tmp_path_factory) -> Iterator[MotoServer]:
    server = MotoServer(tmp_path_factory.mktemp("moto"))
    yield server
    server.stop()


@pytest.fixture
def aws_env(monkeypatch) -> None:
    for name, value in AWS_TEST_ENV.items():
        monkeypatch.setenv(name, value)


@pytest.fixture(params=["local", "s3"])
def store(request, tmp_path, aws_env):
    """Each store kind, empty: a fresh folder, or a fresh bucket prefix on moto."""
    if request.param == "local":
        from services.storage import LocalStore

        return LocalStore(tmp_path / "store")
    from services.storage.s3 import S3Store

    moto = request.getfixturevalue("moto")
    bucket = f"lens-{uuid.uuid4().hex[:10]}"
    moto.create_bucket(bucket)
    return S3Store(bucket, "farm/", endpoint_url=moto.endpoint_url)
