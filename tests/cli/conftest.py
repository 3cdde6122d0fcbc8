"""Fixtures of the `lens farm` CLI tests: the session's mini farm (real uvicorn + a real worker), see minifarm.py."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "client"))

from minifarm import (  # noqa: E402
    FinishedJob,
    IdleFarm,
    MiniFarm,
    finished_pipeline,
    idle_farm,
    micro_scene,
    mini_farm,
)


@pytest.fixture(scope="session")
def farm(request, tmp_path_factory) -> MiniFarm:
    return mini_farm(request, tmp_path_factory)


@pytest.fixture(scope="session")
def idle(request, tmp_path_factory) -> IdleFarm:
    return idle_farm(request, tmp_path_factory)


@pytest.fixture(scope="session")
def scene_id(request, farm, tmp_path_factory) -> str:
    return micro_scene(request, farm, tmp_path_factory)


@pytest.fixture(scope="session")
def pipeline_job(request, farm, scene_id) -> FinishedJob:
    return finished_pipeline(request, farm, scene_id)
