"""Fixtures of the in-process worker tests: the real workers' Celery app over a SQLite job store, a local object
store and kombu's in-memory broker. Tasks run with `Task.apply` (the same `__call__` a worker runs); what they
send stays in the in-memory queues, where `sent` reads it."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from services.contracts import Queue
from services.db import Database, Job, JobStage
from services.storage import LocalStore
from workers.celery_app import create_app
from workers.settings import WorkerSettings


@dataclass
class Workers:
    """A worker app and the stores it uses."""

    app: object
    settings: WorkerSettings
    db: Database
    store: LocalStore
    root: Path

    def run(self, task: str, **kwargs) -> None:
        """Run `task` here, as a worker would (Celery's `apply`: a real request context, no broker)."""
        self.app.tasks[task].apply(kwargs=kwargs)

    def sent(self, queue: Queue) -> list[tuple[str, dict]]:
        """(task name, kwargs) of every message waiting in `queue`, taken out of it."""
        messages = []
        with self.app.connection_for_read() as connection:
            channel = connection.default_channel
            while (message := channel.basic_get(queue.value)) is not None:
                messages.append((message.headers["task"], message.decode()[1]))
        return messages

    def job(self, job_id: str) -> Job:
        with self.db.session() as session:
            job = session.get(Job, job_id)
            session.expunge(job)
            return job

    def add_job(self, kind: str, request: dict, stages: tuple[str, ...], **fields) -> str:
        with self.db.session() as session:
            job = Job(kind=kind, request=request, request_hash="", stages=[
                JobStage(position=i, name=name) for i, name in enumerate(stages)], **fields)
            session.add(job)
            session.flush()
            return job.id


@pytest.fixture
def workers(tmp_path) -> Iterator[Workers]:
    threads = torch.get_num_threads()
    settings = WorkerSettings(
        data_dir=tmp_path,
        database_url=f"sqlite:///{tmp_path / 'lens.db'}",
        storage_url=(tmp_path / "storage").as_uri(),
        broker_url="memory://",
        chunk_max_attempts=2,
        retry_delay_s=0.0,
    )
    db = Database(settings.resolved_database_url)
    db.migrate()
    app = create_app(settings)
    workers = Workers(app, settings, db, LocalStore(tmp_path / "storage"), tmp_path)
    for queue in Queue:  # kombu's in-memory broker is shared by every app in the process
        workers.sent(queue)
    yield workers
    app.lens_services.close()
    db.dispose()
    torch.set_num_threads(threads)

