"""The transactional outbox: a job's entry task is a row of `dispatch_outbox`, written in the transaction that
creates the job, and sent to the broker only after that transaction committed.

    API      INSERT job + stages + outbox record; COMMIT; send; mark the record sent (or note the failure)
    reconciler  every pass: each unsent record whose `next_attempt_at` has come is claimed (a conditional
             UPDATE moves `next_attempt_at` on by the backoff, so one reconciler of several sends it), sent,
             and marked sent; a failed send waits `Settings.dispatch_retry_delay_s(attempts)` (doubling)

A job therefore reaches the broker once the broker is up, whatever happened to the API process or the broker
between the commit and the send; a record whose job ended (cancelled) is closed without a send. A duplicate send
(the API's send succeeded and its process died before marking) is harmless: tasks are idempotent.
Functions take an open session; the caller commits.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from services.db.models import DispatchRecord, Job
from services.domain.stages import TaskName
from services.domain.vocabulary import JobState

Sender = Callable[[TaskName, dict[str, Any], str, int], None]
"""Sends (task, keyword arguments, task id, priority) to the broker; raises when the broker cannot take it."""

_ACTIVE = (JobState.queued.value, JobState.running.value)


@dataclass(frozen=True)
class Pending:
    """An outbox record still to be sent."""

    id: int
    job_id: str
    task: TaskName
    task_id: str
    payload: dict[str, Any]
    priority: int
    attempts: int
    job_state: str | None


def record_values(job_id: str, task: TaskName, payload: dict[str, Any], task_id: str, priority: int,
                  now: datetime, first_retry_s: float) -> dict[str, Any]:
    """The columns of a new, unsent outbox record (for an INSERT in the job's own transaction). The writer sends it
    right after its commit; the reconciler takes it only `first_retry_s` later (the writer died in between)."""
    return {"job_id": job_id, "task": TaskName(task).value, "task_id": task_id, "payload": payload,
            "priority": priority, "attempts": 0, "last_error": None, "created_at": now,
            "next_attempt_at": now + timedelta(seconds=first_retry_s), "sent_at": None}


def mark_sent(session: Session, job_id: str, now: datetime, record_id: int | None = None,
              dispatched: bool = False) -> None:
    """The broker took the job's task (`record_id`, or every unsent record of the job): the record is closed and,
    unless `dispatched` (the API wrote the job with its `dispatched_at` already), the job's `dispatched_at` says
    when."""
    where = [DispatchRecord.job_id == job_id, DispatchRecord.sent_at.is_(None)]
    if record_id is not None:
        where.append(DispatchRecord.id == record_id)
    session.execute(update(DispatchRecord).where(*where).values(sent_at=now, last_error=None))
    if not dispatched:
        session.execute(update(Job).where(Job.id == job_id, Job.dispatched_at.is_(None)).values(dispatched_at=now))


def mark_failed(session: Session, job_id: str, error: str, now: datetime, retry_delay: Callable[[int], float],
                record_id: int | None = None) -> None:
    """A send failed: one more failed attempt, the error kept, the next send after the backoff; the job's
    `dispatched_at` is cleared (nothing of it is in the broker)."""
    where = [DispatchRecord.job_id == job_id, DispatchRecord.sent_at.is_(None)]
    if record_id is not None:
        where.append(DispatchRecord.id == record_id)
    for record in session.execute(select(DispatchRecord.id, DispatchRecord.attempts).where(*where)).all():
        attempts = record.attempts + 1
        session.execute(
            update(DispatchRecord).where(DispatchRecord.id == record.id)
            .values(attempts=attempts, last_error=error[:2000],
                    next_attempt_at=now + timedelta(seconds=retry_delay(attempts)))
        )
    session.execute(update(Job).where(Job.id == job_id).values(dispatched_at=None))


def unsent_jobs(session: Session, job_ids: list[str]) -> set[str]:
    """Those of `job_ids` that have a record still to send."""
    if not job_ids:
        return set()
    return set(session.scalars(
        select(DispatchRecord.job_id).where(DispatchRecord.job_id.in_(job_ids), DispatchRecord.sent_at.is_(None))
    ))


def unsent(session: Session, job_id: str) -> bool:
    """Whether the job has a record still to send."""
    return session.scalar(
        select(DispatchRecord.id).where(DispatchRecord.job_id == job_id, DispatchRecord.sent_at.is_(None)).limit(1)
    ) is not None


def due(session: Session, now: datetime, limit: int = 500) -> list[Pending]:
    """Unsent records whose next send has come, oldest first, with their job's state."""
    rows = session.execute(
        select(DispatchRecord.id, DispatchRecord.job_id, DispatchRecord.task, DispatchRecord.task_id,
               DispatchRecord.payload, DispatchRecord.priority, DispatchRecord.attempts, Job.state)
        .join(Job, Job.id == DispatchRecord.job_id, isouter=True)
        .where(DispatchRecord.sent_at.is_(None), DispatchRecord.next_attempt_at <= now)
        .order_by(DispatchRecord.next_attempt_at, DispatchRecord.id)
        .limit(limit)
    ).all()
    return [Pending(row.id, row.job_id, TaskName(row.task), row.task_id, dict(row.payload), row.priority,
                    row.attempts, None if row.state is None else str(row.state)) for row in rows]


def claim(session: Session, record: Pending, now: datetime, retry_delay: Callable[[int], float]) -> bool:
    """Take `record` for one send: its `next_attempt_at` moves on by the backoff, guarded by its still being due,
    so of several reconcilers exactly one sends it; False when another one took it."""
    return session.execute(
        update(DispatchRecord)
        .where(DispatchRecord.id == record.id, DispatchRecord.sent_at.is_(None), DispatchRecord.next_attempt_at <= now)
        .values(next_attempt_at=now + timedelta(seconds=retry_delay(record.attempts + 1)))
    ).rowcount == 1


def close_without_send(session: Session, record: Pending, now: datetime) -> None:
    """The record's job ended before its task was sent (cancelled, failed): nothing to send."""
    session.execute(
        update(DispatchRecord).where(DispatchRecord.id == record.id, DispatchRecord.sent_at.is_(None))
        .values(sent_at=now, last_error=f"not sent: the job is {record.job_state or 'deleted'}")
    )


def needs_send(record: Pending) -> bool:
    """A record is sent while its job is still active (queued, or running: a pipeline's next stage)."""
    return record.job_state in _ACTIVE
