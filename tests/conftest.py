"""Shared test fixtures."""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

# Concurrent torch processes should each use one thread (DESIGN.md); the suite runs on 2 cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"
CACHES = ("__pycache__/", ".pytest_cache/")
"""What `git status --ignored` may show that the suite does not write itself (Python's and pytest's caches)."""

# Hypothesis keeps its examples and caches in the temp folder, not in a .hypothesis folder of the checkout.
os.environ.setdefault("HYPOTHESIS_STORAGE_DIRECTORY", str(Path(tempfile.gettempdir()) / "lens-farm-hypothesis"))


def tree_state() -> set[str] | None:
    """The checkout's `git status --porcelain --ignored` lines, caches left out; None outside a git checkout."""
    git = shutil.which("git")
    if git is None:
        return None
    result = subprocess.run([git, "status", "--porcelain", "--ignored"], cwd=REPO_ROOT, capture_output=True,
                            text=True, timeout=60)
    if result.returncode != 0:
        return None
    return {line for line in result.stdout.splitlines() if not line.endswith(CACHES)}


def pytest_sessionstart(session: pytest.Session) -> None:
    session.config.stash[TREE_BEFORE] = tree_state()


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """Tests write only to temporary folders: a file the session added to or changed in the checkout fails it."""
    before = session.config.stash.get(TREE_BEFORE, None)
    after = tree_state()
    if before is None or after is None or after <= before:
        return
    written = "\n".join(sorted(after - before))
    message = f"tests wrote into the checkout (use tmp_path), or it was edited during the run:\n{written}"
    session.config.get_terminal_writer().line(f"\n{message}", red=True)
    session.exitstatus = pytest.ExitCode.TESTS_FAILED


TREE_BEFORE = pytest.StashKey[set[str] | None]()


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The read-only real datasets in ../shared/data (see its README)."""
    if not SHARED_DATA.is_dir():
        pytest.fail(f"real data folder {SHARED_DATA} is missing; the project expects ../shared/data beside it")
    return SHARED_DATA
