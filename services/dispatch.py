"""Hands work to Celery by task name (`send_task`). The API never imports worker code.

Only ids cross the broker (`services.contracts` payloads); each task goes to the queue its name maps to.
"""

from __future__ import annotations

from celery import Celery
from pydantic import BaseModel

from services.contracts import BROKER_TRANSPORT_OPTIONS, TASK_QUEUES, TaskName, celery_priority


def broker_transport_options(key_prefix: str = "", connect_timeout_s: float = 2.0) -> dict:
    """Kombu Redis transport options shared by the API and the workers."""
    options = {**BROKER_TRANSPORT_OPTIONS, "socket_connect_timeout": connect_timeout_s}
    if key_prefix:
        options["global_keyprefix"] = key_prefix
    return options


def send_task(celery: Celery, task: TaskName, payload: BaseModel | dict, task_id: str, priority: int = 5,
              headers: dict | None = None):
    """Send `task` by name to the queue it maps to, `payload` (ids only) as its keyword arguments, at the job's
    `priority` (0-9, higher first); the AsyncResult. The API's `Dispatcher` and the workers' `JobContext` send
    through this one function."""
    return celery.send_task(
        task.value,
        kwargs=payload.model_dump(mode="json") if isinstance(payload, BaseModel) else dict(payload),
        task_id=task_id,
        queue=TASK_QUEUES[task].value,
        priority=celery_priority(priority),
        **({"headers": headers} if headers else {}),
    )


class DispatchError(RuntimeError):
    """The broker could not take the task."""


class Dispatcher:
    """A Celery app used only to send tasks by name."""

    def __init__(self, broker_url: str, connect_timeout_s: float = 2.0, key_prefix: str = "") -> None:
        self.broker_url = broker_url
        self.celery = Celery("lens-api", broker=broker_url, set_as_current=False)
        self.celery.conf.update(
            broker_transport_options=broker_transport_options(key_prefix, connect_timeout_s),
            broker_connection_timeout=connect_timeout_s,
            broker_connection_retry=False,
            task_publish_retry_policy={"max_retries": 1, "interval_start": 0, "interval_step": 0.2},
            task_serializer="json",
            accept_content=["json"],
        )

    def send(self, task: TaskName, payload: BaseModel | dict, task_id: str, priority: int = 5) -> str:
        """Send `task` with `payload` (a contracts model, or its JSON dict from the dispatch outbox) as its keyword
        arguments; the task id. DispatchError when the broker fails."""
        try:
            result = send_task(self.celery, task, payload, task_id, priority)
        except Exception as exc:  # kombu raises many transport-specific types
            raise DispatchError(f"broker {self._safe_url()}: could not send {task.value}: {exc}") from exc
        return result.id

    def revoke(self, task_id: str) -> None:
        """Ask workers to drop a task that has not started (best effort; workers also check the job state)."""
        try:
            self.celery.control.revoke(task_id)
        except Exception as exc:
            raise DispatchError(f"broker {self._safe_url()}: could not revoke {task_id}: {exc}") from exc

    def ping(self) -> None:
        """Raise DispatchError when the broker cannot be reached (readiness probe)."""
        try:
            with self.celery.connection_for_write() as connection:
                connection.ensure_connection(max_retries=1, timeout=self.celery.conf.broker_connection_timeout)
        except Exception as exc:
            raise DispatchError(f"broker {self._safe_url()}: unreachable: {exc}") from exc

    def close(self) -> None:
        self.celery.close()

    def _safe_url(self) -> str:
        """The broker URL without its password."""
        from kombu.utils.url import maybe_sanitize_url

        return maybe_sanitize_url(self.broker_url)
