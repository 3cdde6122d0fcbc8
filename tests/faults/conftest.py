"""The fault tests share one farm of real processes (tests/faults/faultfarm.py); each test breaks part of it and
the fixture starts again whatever it left broken."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from faultfarm import FaultFarm  # noqa: E402


@pytest.fixture(scope="session")
def fault_farm_session(tmp_path_factory) -> Iterator[FaultFarm]:
    farm = FaultFarm(tmp_path_factory.mktemp("faults"))
    yield farm
    farm.stop()


@pytest.fixture
def farm(fault_farm_session) -> Iterator[FaultFarm]:
    yield fault_farm_session
    fault_farm_session.ensure_healthy()
