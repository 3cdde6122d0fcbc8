"""Heartbeat file and health checks; the `lens worker` / `lens trainer` commands' arguments."""

from __future__ import annotations

import json
import os
import time

from click.testing import CliRunner

from services.cli import main
from workers.health import main as health_main
from workers.heartbeat import Heartbeat, check_heartbeat


def test_heartbeat_file_is_fresh_then_stale(tmp_path):
    path = tmp_path / "worker.alive"
    assert not check_heartbeat(path, 10).healthy
    Heartbeat(path, 1.0, {"node": "gpu1@host"}).beat()
    record = json.loads(path.read_text())
    assert record["pid"] == os.getpid() and record["node"] == "gpu1@host"
    assert check_heartbeat(path, 10).healthy
    stale = check_heartbeat(path, 10, now=time.time() + 25)
    assert not stale.healthy and stale.age_s > 24 and "limit 10 s" in stale.message


def test_heartbeat_thread_keeps_beating(tmp_path):
    path = tmp_path / "worker.alive"
    heartbeat = Heartbeat(path, 0.05)
    heartbeat.start()
    first = json.loads(path.read_text())["beat_at"]
    time.sleep(0.3)
    heartbeat.stop()
    assert json.loads(path.read_text())["beat_at"] > first


def test_health_commands_exit_0_when_fresh_and_1_when_stale(tmp_path):
    path = tmp_path / "worker.alive"
    runner = CliRunner()
    assert health_main([str(path)]) == 1
    result = runner.invoke(main, ["worker", "--healthcheck", "--heartbeat-file", str(path)])
    assert result.exit_code == 1 and "no heartbeat file" in result.output
    Heartbeat(path, 1.0).beat()
    assert health_main([str(path), "--max-age", "5"]) == 0
    assert runner.invoke(main, ["trainer", "--healthcheck", "--heartbeat-file", str(path)]).exit_code == 0
    old = time.time() - 100
    os.utime(path, (old, old))
    assert runner.invoke(main, ["worker", "--healthcheck", "--heartbeat-file", str(path), "--max-age", "30"]
                         ).exit_code == 1


def test_worker_commands_are_registered_and_check_their_queues():
    runner = CliRunner()
    listing = runner.invoke(main, ["--help"]).output
    assert "worker" in listing and "trainer" in listing
    result = runner.invoke(main, ["worker", "--queues", "gpu,render"])
    assert result.exit_code == 2 and "expected a comma-separated subset of gpu, cpu, train" in result.output
    assert runner.invoke(main, ["worker", "--healthcheck"]).exit_code == 2  # needs --heartbeat-file


def test_the_trainer_service_has_its_own_entry_point():
    import subprocess
    import sys

    result = subprocess.run([sys.executable, "-m", "workers.trainer", "--help"], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0 and "CoordiNet training jobs from the `train` queue" in result.stdout
