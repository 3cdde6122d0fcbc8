"""Prometheus' multiprocess mode, set up before `prometheus_client` is imported (it reads
`PROMETHEUS_MULTIPROC_DIR` once, at import): this module must not import it. `services.prometheus` has the rest."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

MULTIPROC_DIR_ENV = "PROMETHEUS_MULTIPROC_DIR"


def multiprocess_dir() -> Path | None:
    """The multiprocess folder of this process (`PROMETHEUS_MULTIPROC_DIR`), or None in single-process mode."""
    value = os.environ.get(MULTIPROC_DIR_ENV, "").strip()
    return Path(value) if value else None


def prepare_multiprocess_dir(path: Path) -> Path:
    """Create `path` and remove the value files a previous run left there (they would be summed in)."""
    path.mkdir(parents=True, exist_ok=True)
    for stale in path.glob("*.db"):
        stale.unlink(missing_ok=True)
    return path


@contextmanager
def multiprocess_mode(processes: int) -> Iterator[Path | None]:
    """For `processes` > 1, multiprocess mode for this process's children: `PROMETHEUS_MULTIPROC_DIR` as given
    (emptied of a previous run's files) or a fresh temporary folder, removed afterwards. Yields the folder (None
    for one process, which keeps its metrics in memory)."""
    if processes <= 1:
        yield multiprocess_dir()
        return
    given = multiprocess_dir()
    if given is not None:
        yield prepare_multiprocess_dir(given)
        return
    folder = Path(tempfile.mkdtemp(prefix="lens-metrics-"))
    os.environ[MULTIPROC_DIR_ENV] = str(folder)
    try:
        yield folder
    finally:
        os.environ.pop(MULTIPROC_DIR_ENV, None)
        shutil.rmtree(folder, ignore_errors=True)
