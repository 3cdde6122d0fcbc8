"""Prometheus exposition shared by the API and the workers (`prometheus_client`): what one scrape reads, the
multiprocess mode of several processes, and the broker's queue depths read from Redis at scrape time.

One process: the metrics live in the process's own `CollectorRegistry` (one per app or worker, never the library's
global one). Several processes (`lens serve --workers N`, a prefork worker): `PROMETHEUS_MULTIPROC_DIR` names a
folder where every process keeps its values in files named by its pid; a scrape, answered by any of them, sums
the files (`MultiProcessCollector`), after marking the processes that are gone as dead (their live gauges are
dropped; their counters and histograms stay, so totals never go backwards). The variable must be set before
`prometheus_client` is first imported, in every process: `lens serve` and `lens worker` set it themselves.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Iterator
from pathlib import Path

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.multiprocess import MultiProcessCollector, mark_process_dead
from prometheus_client.registry import Collector

from services.contracts import BROKER_TRANSPORT_OPTIONS, MAX_PRIORITY, Queue
from services.prometheus_env import multiprocess_dir

CONTENT_TYPE = CONTENT_TYPE_LATEST
_PID_FILE = re.compile(r"_(\d+)\.db$")
UNACKED_KEY = "unacked"
"""Kombu's Redis hash of delivered, unacknowledged messages (tasks a worker is running)."""


def _alive(pid: int) -> bool:
    """Whether `pid` runs: a killed worker its supervisor has not reaped yet (a zombie) counts as dead."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return True  # no procfs (macOS): the signal said it exists
    return state not in ("Z", "X")


def remove_dead_processes(path: Path) -> list[int]:
    """Mark every process with value files in `path` that no longer runs as dead; the pids marked."""
    pids = {int(match.group(1)) for file in path.glob("*.db") if (match := _PID_FILE.search(file.name))}
    dead = sorted(pid for pid in pids if not _alive(pid))
    for pid in dead:
        mark_process_dead(pid, str(path))
    return dead


class ScrapeView:
    """What one scrape reads, as a registry-like object (`generate_latest` and `start_http_server` only call its
    `collect()`): this process's metrics or, in multiprocess mode, every process's summed, then the collectors
    that read their values at scrape time (job store, broker, heartbeat file)."""

    def __init__(self, local: CollectorRegistry, scrape_time: Iterable[Collector] = ()) -> None:
        self.local = local
        self.scrape_time = list(scrape_time)

    def collect(self) -> Iterator:
        folder = multiprocess_dir()
        if folder is None:
            yield from self.local.collect()
        else:
            remove_dead_processes(folder)
            yield from MultiProcessCollector(None, path=str(folder)).collect()
        for collector in self.scrape_time:
            yield from collector.collect()


def exposition(local: CollectorRegistry, scrape_time: Iterable[Collector] = ()) -> bytes:
    """The text exposition of one scrape (see ScrapeView)."""
    return generate_latest(ScrapeView(local, scrape_time))


# ---- the broker ---------------------------------------------------------------------------------------------------
def queue_keys(queue: str) -> list[tuple[int, str]]:
    """(job priority, Redis list key) of each priority step of `queue`. Kombu keeps one list per step: the queue's
    name for step 0, `name<sep>N` above; the farm sends a job of priority p at step MAX_PRIORITY - p
    (`services.contracts.celery_priority`), so list `gpu` holds priority-9 jobs and `gpu:9` priority-0 ones."""
    sep = BROKER_TRANSPORT_OPTIONS["sep"]
    return [(MAX_PRIORITY - step, queue if step == 0 else f"{queue}{sep}{step}")
            for step in BROKER_TRANSPORT_OPTIONS["priority_steps"]]


class QueueDepthCollector:
    """`lens_queue_depth{queue, priority}` (tasks waiting), `lens_queue_unacked` (tasks delivered to a worker and
    not yet acknowledged: running) and `lens_broker_up`, read from Redis in one pipelined round trip per scrape."""

    def __init__(self, redis_client, key_prefix: str = "") -> None:
        self.redis = redis_client
        self.key_prefix = key_prefix

    def describe(self) -> list:
        return self._families()

    def _families(self) -> list[GaugeMetricFamily]:
        return [
            GaugeMetricFamily("lens_queue_depth", "Tasks waiting in the broker, by queue and job priority "
                              "(9 most urgent).", labels=["queue", "priority"]),
            GaugeMetricFamily("lens_queue_unacked", "Tasks delivered to a worker and not yet acknowledged "
                              "(running, or held by a lost worker until the visibility timeout)."),
            GaugeMetricFamily("lens_broker_up", "1 when the broker answered this scrape, 0 when it did not."),
        ]

    def collect(self) -> Iterator[GaugeMetricFamily]:
        depth, unacked, up = self._families()
        keys = [(queue.value, priority, key) for queue in Queue for priority, key in queue_keys(queue.value)]
        try:
            pipe = self.redis.pipeline(transaction=False)
            for _, _, key in keys:
                pipe.llen(self.key_prefix + key)
            pipe.hlen(self.key_prefix + UNACKED_KEY)
            *lengths, running = pipe.execute()
        except Exception:  # redis raises several types (connection, timeout, auth): the scrape still answers
            up.add_metric([], 0)
            yield up
            return
        for (queue, priority, _), length in zip(keys, lengths, strict=True):
            depth.add_metric([queue, str(priority)], length)
        unacked.add_metric([], running)
        up.add_metric([], 1)
        yield from (depth, unacked, up)


