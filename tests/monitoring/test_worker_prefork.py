"""A prefork worker (`lens worker --concurrency 2 --metrics-port P`) runs its tasks in child processes; its
exporter, in the main process, serves what the children counted (multiprocess mode, PROMETHEUS_MULTIPROC_DIR).

By hand: 6 `lens.validate_scene` messages for jobs that do not exist; each is dropped by a child after it looked
the job up, and every run is timed, so the worker's scrape says 6 for that task, though the main process ran none
(the value files that hold them belong to child pids only)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import redis
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.multiprocess import MultiProcessCollector
from prometheus_client.parser import text_string_to_metric_families

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "api"))

from farm_servers import BIN, REDIS_TEST_DB, REPO_ROOT, TEST_SECRET, _stop, _wait, free_port  # noqa: E402

TASKS = 6


def validate_count(text: str) -> float:
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == "lens_task_duration_seconds_count" and sample.labels == {"task": "lens.validate_scene"}:
                return sample.value
    return 0.0


def pid_count(folder: Path, pid: int, scratch: Path) -> float:
    """The validate_scene runs in `pid`'s value files alone."""
    alone = scratch / f"pid-{pid}"
    alone.mkdir()
    for path in folder.glob(f"*_{pid}.db"):
        shutil.copy(path, alone / path.name)
    registry = CollectorRegistry()
    MultiProcessCollector(registry, path=str(alone))
    return validate_count(generate_latest(registry).decode())


def test_prefork_children_are_summed_by_the_worker_exporter(tmp_path):
    from services.contracts import TaskName, ValidateScenePayload
    from services.db import Database
    from services.dispatch import Dispatcher

    database_url = f"sqlite:///{tmp_path / 'lens.db'}"
    db = Database(database_url)
    db.migrate()
    db.dispose()
    prefix = f"lens-test-{uuid.uuid4().hex[:8]}:"
    broker_url = f"redis://127.0.0.1:6379/{REDIS_TEST_DB}"
    folder = tmp_path / "multiproc"
    port = free_port()
    heartbeat = tmp_path / "worker.alive"
    env = {**os.environ, "LENS_ENV": "development", "LENS_DATA_DIR": str(tmp_path), "LENS_DATABASE_URL": database_url,
           "LENS_SECRET_KEY": TEST_SECRET, "LENS_STORAGE_URL": (tmp_path / "storage").as_uri(),
           "LENS_BROKER_URL": broker_url, "LENS_BROKER_KEY_PREFIX": prefix, "LENS_RECONCILE_INTERVAL_S": "0",
           "LENS_METRICS_ADDR": "127.0.0.1", "PROMETHEUS_MULTIPROC_DIR": str(folder)}
    log = tmp_path / "worker.log"
    with log.open("wb") as out:
        process = subprocess.Popen([str(BIN / "lens"), "worker", "--queues", "cpu", "--concurrency", "2",
                                    "--metrics-port", str(port), "--heartbeat-file", str(heartbeat),
                                    "--name", "prefork@%h"], cwd=REPO_ROOT, env=env, stdout=out,
                                   stderr=subprocess.STDOUT)
    dispatcher = Dispatcher(broker_url, 2.0, prefix)
    try:
        _wait(heartbeat.is_file, 180, process, log, "lens worker --concurrency 2")
        for index in range(TASKS):
            dispatcher.send(TaskName.validate_scene, ValidateScenePayload(job_id=f"no-such-job-{index}",
                                                                          scene_id="no-such-scene"), f"t-{index}")
        deadline = time.monotonic() + 120
        count = 0.0
        while time.monotonic() < deadline and count < TASKS:
            count = validate_count(httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=10).text)
            time.sleep(0.3)
        assert count == TASKS, log.read_text()[-3000:]
        # Counted by the children, served by the main process: the main process's own files (it creates the
        # unlabelled families at start) hold none of them.
        pids = {int(path.stem.rsplit("_", 1)[1]) for path in folder.glob("histogram_*.db")}
        children = pids - {process.pid}
        assert children and sum(pid_count(folder, pid, tmp_path) for pid in children) == TASKS
        assert pid_count(folder, process.pid, tmp_path) == 0
    finally:
        dispatcher.close()
        _stop(process)
        client = redis.Redis(host="127.0.0.1", port=6379, db=REDIS_TEST_DB)
        for key in client.scan_iter(match=f"{prefix}*"):
            client.delete(key)
        client.close()
