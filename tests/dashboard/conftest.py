"""Fixtures of the dashboard tests: the session's mini farm (real uvicorn + a real worker) (minifarm.py)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "client"))

from minifarm import farm, idle, pipeline_job, scene_id  # noqa: E402, F401  (pytest fixtures, found by name)
