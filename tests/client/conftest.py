"""Fixtures of the Python client tests: the session's mini farm (real uvicorn + a real worker) (minifarm.py)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from minifarm import farm, idle, pipeline_job, scene_id  # noqa: E402, F401  (pytest fixtures, found by name)
from regressor_model import regressor_model  # noqa: E402, F401  (tests/api, on the path through minifarm)
