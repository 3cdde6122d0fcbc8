"""`lens-client` as its own distribution: built from lens_client/pyproject.toml and installed into a fresh venv, it
pulls httpx and pydantic and none of the farm's heavy dependencies, and it imports and builds a client there."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO_ROOT = Path(__file__).resolve().parents[2]
HEAVY = {"torch", "torchvision", "celery", "boto3", "sqlalchemy", "psycopg", "matplotlib", "scipy", "fastapi",
         "redis", "numpy", "lens-farm"}


def test_the_client_installs_alone_without_the_farms_dependencies(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    source = tmp_path / "src" / "lens_client"  # a copy: building writes build/ and *.egg-info beside the sources
    shutil.copytree(REPO_ROOT / "lens_client", source, ignore=shutil.ignore_patterns("__pycache__"))
    install = subprocess.run([str(python), "-m", "pip", "install", "--quiet", str(source)],
                             capture_output=True, text=True, timeout=600)
    assert install.returncode == 0, install.stderr[-3000:]
    listed = subprocess.run([str(python), "-m", "pip", "list", "--format", "json"], capture_output=True, text=True,
                            check=True, timeout=120)
    installed = {package["name"].lower() for package in json.loads(listed.stdout)}
    assert {"lens-client", "httpx", "pydantic"} <= installed
    assert installed & HEAVY == set()
    script = ("import sys, lens_client; c = lens_client.LensClient('http://127.0.0.1:9', api_key='k'); "
              "print(lens_client.__file__); print(sorted(m for m in ('torch', 'services', 'lens_core') "
              "if m in sys.modules))")
    run = subprocess.run([str(python), "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    location, loaded = run.stdout.splitlines()
    assert str(venv) in location and loaded == "[]"  # the installed copy, not the repository's
