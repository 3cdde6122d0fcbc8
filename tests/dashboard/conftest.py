"""Fixtures of the dashboard tests: the session's mini farm (real uvicorn + a real worker) (minifarm.py)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "client"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from browser import chromium_page  # noqa: E402
from minifarm import farm, idle, pipeline_job, scene_id  # noqa: E402, F401  (pytest fixtures, found by name)


@pytest.fixture
def browser_page(tmp_path):
    """A fresh headless Chromium page (profile in the test's temp folder) and the problems it reports."""
    yield from chromium_page(tmp_path)
