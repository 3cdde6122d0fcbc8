"""`lens serve --workers 2`: two uvicorn processes share PROMETHEUS_MULTIPROC_DIR, and /metrics, whichever process
answers it, counts the requests both served.

Requests go out on fresh connections until both processes have served some (each process's own count is read
from its value files alone, with prometheus_client's MultiProcessCollector over a copy of just that pid's files).
By hand: N requests to /healthz in all, so every scrape says N for route /healthz, while each process's own count
is below N. Then one process is killed: the next scrape drops its live gauge file (requests in progress) and still
counts its N_1 requests, so it still says N."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
from prometheus_client import CollectorRegistry
from prometheus_client.multiprocess import MultiProcessCollector

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "api"))

from farm_servers import BIN, REPO_ROOT, TEST_SECRET, _stop, _wait, free_port  # noqa: E402

BATCH = 10
MAX_REQUESTS = 400


def healthz_count(registry: CollectorRegistry) -> float:
    for family in registry.collect():
        for sample in family.samples:
            if sample.name == "lens_http_requests_total" and sample.labels.get("route") == "/healthz":
                return sample.value
    return 0.0


def per_process_counts(folder: Path, scratch: Path) -> dict[int, float]:
    """Requests to /healthz served by each pid, from that pid's value files only."""
    pids = sorted({int(path.stem.rsplit("_", 1)[1]) for path in folder.glob("counter_*.db")})
    counts = {}
    for pid in pids:
        alone = scratch / str(pid)
        alone.mkdir(exist_ok=True)
        for path in folder.glob(f"*_{pid}.db"):
            shutil.copy(path, alone / path.name)
        registry = CollectorRegistry()
        MultiProcessCollector(registry, path=str(alone))
        counts[pid] = healthz_count(registry)
        shutil.rmtree(alone)
    return counts


def scrape_healthz(base_url: str, key: str) -> float:
    """/metrics' count for /healthz, on a fresh connection (either process may answer)."""
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(f"{base_url}/metrics", headers={"Authorization": f"Bearer {key}"}, timeout=10).text
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == "lens_http_requests_total" and sample.labels == {
                    "method": "GET", "route": "/healthz", "status": "200"}:
                return sample.value
    return 0.0


def test_metrics_sum_both_uvicorn_processes(tmp_path):
    from services.api.auth import create_key
    from services.db import Database

    folder = tmp_path / "multiproc"
    database_url = f"sqlite:///{tmp_path / 'lens.db'}"
    db = Database(database_url)
    db.migrate()
    with db.session() as session:
        key = create_key(session, TEST_SECRET, "multiprocess").token
    db.dispose()
    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    env = {**os.environ, "LENS_ENV": "development", "LENS_DATA_DIR": str(tmp_path), "LENS_DATABASE_URL": database_url,
           "LENS_SECRET_KEY": TEST_SECRET, "LENS_STORAGE_URL": (tmp_path / "storage").as_uri(),
           "LENS_BROKER_URL": f"redis://127.0.0.1:{free_port()}/0", "LENS_BROKER_TIMEOUT_S": "0.2",
           "PROMETHEUS_MULTIPROC_DIR": str(folder)}
    folder.mkdir()
    (folder / "counter_999999.db").write_bytes(b"left by an earlier run")  # `lens serve` empties the folder
    log = tmp_path / "serve.log"
    with log.open("wb") as out:
        process = subprocess.Popen([str(BIN / "lens"), "serve", "--port", str(port), "--workers", "2",
                                    "--log-level", "info"], cwd=REPO_ROOT, env=env, stdout=out,
                                   stderr=subprocess.STDOUT)
    try:
        _wait(lambda: _up(base_url), 180, process, log, "lens serve --workers 2")
        assert not (folder / "counter_999999.db").exists()
        sent = 0
        counts: dict[int, float] = {}
        while sent < MAX_REQUESTS:
            for _ in range(BATCH):
                assert httpx.get(f"{base_url}/healthz", timeout=10).status_code == 200  # a new connection each
            sent += BATCH
            counts = per_process_counts(folder, tmp_path)
            if sum(1 for count in counts.values() if count > 0) >= 2:
                break
        # A request is counted just after its response is sent: read again until two reads agree.
        while True:
            time.sleep(0.3)
            again = per_process_counts(folder, tmp_path)
            if again == counts:
                break
            counts = again
        # The _up() probes count too: they went to /healthz as well. (A process the supervisor replaced keeps its
        # files, so there may be more than two pids.)
        total = sum(counts.values())
        served = [pid for pid, count in counts.items() if count > 0]
        assert len(served) >= 2 and all(counts[pid] < total for pid in served), counts
        assert total >= sent
        for _ in range(6):  # several scrapes: each answered by either process, each says the sum of both
            assert scrape_healthz(base_url, key) == total
        # A process that dies: its live gauge (requests in progress) goes at the next scrape, its counts stay.
        dead = next(pid for pid in served if Path(f"/proc/{pid}").exists())
        os.kill(dead, signal.SIGKILL)
        _wait(lambda: not Path(f"/proc/{dead}").exists() or _zombie(dead), 20, process, log, "the killed worker")
        assert list(folder.glob(f"gauge_livesum_{dead}.db"))
        assert scrape_healthz(base_url, key) == total
        assert not list(folder.glob(f"gauge_livesum_{dead}.db"))
    finally:
        _stop(process)
        time.sleep(0.1)


def _up(base_url: str) -> bool:
    try:
        return httpx.get(f"{base_url}/healthz", timeout=1).status_code == 200
    except httpx.HTTPError:
        return False


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z"
    except OSError:
        return True
