"""The monitoring tests' fixture: a real farm with a real Prometheus scraping it (monitored_farm.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from monitored_farm import MonitoredRun, monitored_run  # noqa: E402


@pytest.fixture(scope="session")
def monitored(tmp_path_factory):
    """The farm after the scenario of monitored_farm.py (started once per session, on first use)."""
    yield from monitored_run(tmp_path_factory)


__all__ = ["MonitoredRun", "monitored"]
