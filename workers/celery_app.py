"""The workers' Celery app on Redis: queues, reliability settings, task routes from `services.contracts`.

- Queues `gpu` (NeRF training, render chunks), `cpu` (scene validation, density volume and virtual cameras,
  render planning and finalising, the pipeline entry) and `train` (CoordiNet training, the trainer service).
- A task is acknowledged after it ran (`acks_late`) and handed back when its worker process dies
  (`task_reject_on_worker_lost`); render chunks count their own attempts in the ledger and fail their job past
  `LENS_CHUNK_MAX_ATTEMPTS`, so a chunk that kills its worker cannot loop forever.
- Each worker process reserves one task at a time (prefetch multiplier 1); Redis hands an unacknowledged task to
  another worker only after `LENS_VISIBILITY_TIMEOUT_S`, well above the longest chunk; tasks still running when
  the broker connection is lost are cancelled (they are redelivered, and are idempotent).
- A render chunk holds a lease in the ledger, renewed while its worker process lives (`workers.leases`): a chunk
  whose worker went silent for `LENS_CHUNK_LEASE_S` is handed to another worker by the reconciler
  (`workers.reconciler`), which every worker consuming `cpu` runs as a child process; it also sends again whatever the
  broker lost (a Redis restart without persistence), from the job store's state.
- With `LENS_METRICS_PORT` set, each worker serves its Prometheus metrics on that port (`workers.metrics`).
- Task names are the stable names of `services.contracts.TaskName`; only ids cross the broker, as JSON.
"""

from __future__ import annotations

import pkgutil

from celery import Celery, signals
from kombu import Queue as KombuQueue

import workers.tasks as tasks_package
from services.contracts import TASK_QUEUES, Queue
from services.dispatch import broker_transport_options
from workers.heartbeat import HEARTBEAT_FILE_SETTING, HEARTBEAT_INTERVAL_SETTING, HeartbeatStep
from workers.metrics import MetricsServerStep
from workers.runtime import WorkerServices, configure_process
from workers.settings import WorkerSettings, load_worker_settings

TASK_MODULES = (
    *(f"workers.tasks.{module.name}" for module in sorted(pkgutil.iter_modules(tasks_package.__path__),
                                                          key=lambda module: module.name)),
    "workers.trainer.tasks",
)
"""Modules defining the farm's tasks: every module of workers/tasks (a new job kind's task module is found
without a list to edit) and the trainer's. Each worker registers all of them and consumes the queues it is given."""


def celery_config(settings: WorkerSettings) -> dict:
    """The Celery settings of every farm worker."""
    transport = broker_transport_options(settings.broker_key_prefix, settings.broker_timeout_s)
    transport["visibility_timeout"] = settings.visibility_timeout_s
    return {
        "broker_url": settings.broker_url,
        "broker_transport_options": transport,
        "broker_connection_retry_on_startup": True,
        "task_serializer": "json",
        "accept_content": ["json"],
        "result_backend": None,
        "task_ignore_result": True,
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "task_acks_on_failure_or_timeout": True,
        "worker_prefetch_multiplier": 1,
        "worker_cancel_long_running_tasks_on_connection_loss": True,
        "worker_hijack_root_logger": True,
        "task_queues": [KombuQueue(queue.value, routing_key=queue.value) for queue in Queue],
        "task_default_queue": Queue.cpu.value,
        "task_routes": {task.value: {"queue": queue.value} for task, queue in TASK_QUEUES.items()},
        "task_create_missing_queues": False,
        HEARTBEAT_INTERVAL_SETTING: settings.heartbeat_interval_s,
        HEARTBEAT_FILE_SETTING: None,
    }


def create_app(settings: WorkerSettings | None = None) -> Celery:
    """The workers' app for `settings` (default: from the `LENS_` environment), with every task registered."""
    settings = settings or load_worker_settings()
    app = Celery("lens-workers", set_as_current=True)
    app.conf.update(celery_config(settings))
    app.lens_services = WorkerServices(settings)
    app.steps["consumer"].add(HeartbeatStep)
    app.steps["worker"].add(MetricsServerStep)

    def child_started(**_) -> None:
        configure_process(settings)  # prefork children: torch threads before the first task

    signals.worker_process_init.connect(child_started, weak=False, dispatch_uid="lens-configure-process")
    for module in TASK_MODULES:
        __import__(module)
    from workers.reconciler import ReconcilerStep  # imports the render tasks: after they are registered

    app.steps["worker"].add(ReconcilerStep)
    app.finalize(auto=True)
    return app
