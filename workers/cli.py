"""`lens worker` and `lens trainer`: run farm workers (any number, on any machines, sharing the queues).

    lens worker --queues gpu --concurrency 1 --heartbeat-file /tmp/lens-worker.alive
    lens worker --healthcheck --heartbeat-file /tmp/lens-worker.alive     # exit 0 when fresh, 1 when stale
    lens worker --queues cpu --metrics-port 9808                           # Prometheus metrics on :9808/metrics
    lens trainer                                                           # the trainer service on `train`

Concurrency 1 runs tasks in the worker process itself (Celery's solo pool); more runs that many child processes
(prefork), each with its own checkpoint cache and one torch thread (`LENS_TORCH_THREADS`).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import click
from pydantic import ValidationError

from services.contracts import Queue
from workers.heartbeat import HEARTBEAT_FILE_SETTING, check_heartbeat

QUEUE_NAMES = tuple(queue.value for queue in Queue)


def _settings():
    from workers.settings import load_worker_settings

    try:
        return load_worker_settings()
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg']}" for e in exc.errors())
        raise click.ClickException(f"bad LENS_* settings: {problems}") from None


def _queues(text: str) -> tuple[str, ...]:
    queues = tuple(dict.fromkeys(part.strip() for part in text.split(",") if part.strip()))
    unknown = [queue for queue in queues if queue not in QUEUE_NAMES]
    if not queues or unknown:
        raise click.BadParameter(f"expected a comma-separated subset of {', '.join(QUEUE_NAMES)}, got {text!r}",
                                 param_hint="--queues")
    return queues


def _healthcheck(heartbeat_file: Path | None, max_age_s: float | None) -> None:
    if heartbeat_file is None:
        raise click.UsageError("--healthcheck needs --heartbeat-file")
    limit = max_age_s if max_age_s is not None else _settings().heartbeat_max_age_s
    status = check_heartbeat(heartbeat_file, limit)
    click.echo(status.message, err=not status.healthy)
    sys.exit(0 if status.healthy else 1)


def run_worker(queues: tuple[str, ...], concurrency: int, heartbeat_file: Path | None, name: str | None,
               loglevel: str, metrics_port: int | None = None) -> None:
    """Run a Celery worker consuming `queues` until it is stopped (SIGTERM: finish the current task, then exit).

    metrics_port: serve Prometheus metrics there (overrides LENS_METRICS_PORT; 0 turns them off). A prefork
    worker exporting metrics runs in multiprocess mode (`services.prometheus.multiprocess_mode`), set up here
    before anything imports prometheus_client."""
    from services.prometheus_env import multiprocess_mode

    settings = _settings()
    if metrics_port is not None:
        settings = settings.model_copy(update={"metrics_port": metrics_port})
    with multiprocess_mode(concurrency if settings.metrics_port else 1):
        from workers.celery_app import create_app

        app = create_app(settings)
        if heartbeat_file is not None:
            app.conf[HEARTBEAT_FILE_SETTING] = str(heartbeat_file.resolve())
        node = name or f"{'-'.join(queues)}-{os.getpid()}@%h"
        app.worker_main([
            "worker", "--queues", ",".join(queues), "--concurrency", str(concurrency),
            "--pool", "solo" if concurrency == 1 else "prefork", "--hostname", node, "--loglevel", loglevel,
            "--without-gossip", "--without-mingle",
        ])


def _common(function):
    options = [
        click.option("--concurrency", "-c", type=click.IntRange(1, 256), default=1, show_default=True,
                     help="Tasks run at once (1: in this process; more: that many child processes)."),
        click.option("--heartbeat-file", type=click.Path(dir_okay=False, path_type=Path), default=None,
                     help="File rewritten every LENS_HEARTBEAT_INTERVAL_S while the worker consumes."),
        click.option("--name", "-n", default=None,
                     help="Celery node name [default: QUEUES-PID@HOST]; unique per worker."),
        click.option("--loglevel", "-l", default="info", show_default=True,
                     type=click.Choice(["debug", "info", "warning", "error"], case_sensitive=False)),
        click.option("--healthcheck", is_flag=True,
                     help="Do not run: exit 0 when --heartbeat-file is fresh, 1 when stale or missing."),
        click.option("--max-age", "max_age_s", type=float, default=None,
                     help="Health check limit, seconds [default: LENS_HEARTBEAT_MAX_AGE_S]."),
        click.option("--metrics-port", type=click.IntRange(0, 65535), default=None,
                     help="Serve Prometheus metrics on this port, 0 for none [default: LENS_METRICS_PORT]."),
    ]
    for option in reversed(options):
        function = option(function)
    return function


@click.command()
@click.option("--queues", "-Q", default="gpu,cpu", show_default=True,
              help=f"Comma-separated queues to consume, of {', '.join(QUEUE_NAMES)}.")
@_common
def worker(queues: str, concurrency: int, heartbeat_file: Path | None, name: str | None, loglevel: str,
           healthcheck: bool, max_age_s: float | None, metrics_port: int | None) -> None:
    """Run a farm worker on QUEUES (settings from LENS_* variables)."""
    if healthcheck:
        _healthcheck(heartbeat_file, max_age_s)
    run_worker(_queues(queues), concurrency, heartbeat_file, name, loglevel, metrics_port)


@click.command()
@_common
def trainer(concurrency: int, heartbeat_file: Path | None, name: str | None, loglevel: str, healthcheck: bool,
            max_age_s: float | None, metrics_port: int | None) -> None:
    """Run the trainer service: CoordiNet training jobs from the `train` queue."""
    if healthcheck:
        _healthcheck(heartbeat_file, max_age_s)
    run_worker((Queue.train.value,), concurrency, heartbeat_file, name or f"trainer-{os.getpid()}@%h", loglevel,
               metrics_port)
