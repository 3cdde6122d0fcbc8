"""The worker heartbeat: a file rewritten every few seconds while the worker consumes from the broker.

`HeartbeatStep` is a bootstep of the Celery consumer: it starts once the worker is connected and consuming, and
stops (the file then goes stale) when the connection is lost or the worker shuts down. A thread writes the file,
so a long task in a solo worker does not make it stale. `check_heartbeat` is the health check
(`lens worker --healthcheck`, `python -m workers.health`): healthy while the file is younger than the limit.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from celery import bootsteps

HEARTBEAT_FILE_SETTING = "lens_heartbeat_file"
"""Celery config key holding the heartbeat path (set by the `lens worker` command)."""
HEARTBEAT_INTERVAL_SETTING = "lens_heartbeat_interval_s"


class Heartbeat:
    """Rewrites `path` (atomically) every `interval_s` seconds from a daemon thread."""

    def __init__(self, path: str | Path, interval_s: float, details: dict | None = None) -> None:
        self.path = Path(path)
        self.interval_s = interval_s
        self.details = dict(details or {})
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def beat(self) -> None:
        """Write the file now: pid, host, details and the time."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        partial = self.path.with_name(f".{self.path.name}.{os.getpid()}.partial")
        record = {"pid": os.getpid(), "host": socket.gethostname(), "beat_at": time.time(), **self.details}
        partial.write_text(json.dumps(record))
        os.replace(partial, self.path)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.beat()
            except OSError:
                pass  # a full or read-only disk makes the file stale, which the health check reports

    def start(self) -> None:
        self.beat()
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="lens-heartbeat", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.interval_s + 1)
            self._thread = None


class HeartbeatStep(bootsteps.StartStopStep):
    """Consumer bootstep: the heartbeat runs while the worker consumes."""

    requires = ("celery.worker.consumer.tasks:Tasks",)

    def __init__(self, parent, **kwargs) -> None:
        super().__init__(parent, **kwargs)
        conf = parent.app.conf
        path = conf.get(HEARTBEAT_FILE_SETTING)
        self.heartbeat = None
        if path:
            interval = float(conf.get(HEARTBEAT_INTERVAL_SETTING) or 5.0)
            self.heartbeat = Heartbeat(path, interval, {"node": parent.hostname})

    def start(self, parent) -> None:
        if self.heartbeat is not None:
            consumer = getattr(parent, "task_consumer", None)
            self.heartbeat.details["queues"] = sorted(q.name for q in consumer.queues) if consumer else []
            self.heartbeat.start()

    def stop(self, parent) -> None:
        if self.heartbeat is not None:
            self.heartbeat.stop()

    shutdown = stop


@dataclass(frozen=True)
class HeartbeatStatus:
    """The result of a health check."""

    healthy: bool
    age_s: float | None
    """Seconds since the last beat (None when there is no file)."""
    message: str


def check_heartbeat(path: str | Path, max_age_s: float, now: float | None = None) -> HeartbeatStatus:
    """Healthy when `path` was written less than `max_age_s` seconds ago."""
    path = Path(path)
    try:
        written = path.stat().st_mtime
    except FileNotFoundError:
        return HeartbeatStatus(False, None, f"{path}: no heartbeat file (worker not started or not consuming)")
    age = (time.time() if now is None else now) - written
    if age > max_age_s:
        return HeartbeatStatus(False, age, f"{path}: last heartbeat {age:.1f} s ago, limit {max_age_s:g} s")
    return HeartbeatStatus(True, age, f"{path}: last heartbeat {age:.1f} s ago")
