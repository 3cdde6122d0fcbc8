"""Shared test fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Concurrent torch processes should each use one thread (DESIGN.md); the suite runs on 2 cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The read-only real datasets in ../shared/data (see its README)."""
    if not SHARED_DATA.is_dir():
        pytest.fail(f"real data folder {SHARED_DATA} is missing; the project expects ../shared/data beside it")
    return SHARED_DATA
