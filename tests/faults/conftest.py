"""The fault tests share one farm of real processes (tests/farm_harness.py's `Farm` with the options of
tests/faults/faultfarm.py); each test breaks part of it and the fixture starts again whatever it left broken."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from farm_harness import Farm  # noqa: E402
from faultfarm import fault_farm_options  # noqa: E402


@pytest.fixture(scope="session")
def fault_farm_session(tmp_path_factory) -> Iterator[Farm]:
    with Farm(tmp_path_factory.mktemp("faults"), fault_farm_options()) as farm:
        yield farm


@pytest.fixture
def farm(fault_farm_session) -> Iterator[Farm]:
    yield fault_farm_session
    fault_farm_session.ensure_healthy()
