"""Job, stage and render-ledger transitions in the job store, each one conditional UPDATE.

Every transition names the states it may leave (`WHERE state IN ...`), so a concurrent cancel from the API is
never overwritten, a redelivered task cannot finish a stage twice, and exactly one of several racing finalisers
wins (its UPDATE reports one row). Functions take an open session; the caller commits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import and_, case, func, literal, or_, select, update
from sqlalchemy.orm import Session

from services.contracts import JobKind, JobState
from services.db import Job, JobStage, RenderChunk, utcnow
from services.db.models import UTCDateTime

ACTIVE = (JobState.queued.value, JobState.running.value)
"""States a job, stage or chunk can still leave."""


@dataclass(frozen=True)
class JobRecord:
    """A job as a task reads it at start."""

    id: str
    kind: JobKind
    state: JobState
    priority: int
    scene_id: str | None
    request: dict[str, Any]
    depends_on: tuple[str, ...]
    stages: dict[str, JobState]
    """State of each stage by name."""


@dataclass(frozen=True)
class ChunkClaim:
    """A render chunk a task now owns."""

    index: int
    first_pose: int
    pose_count: int
    attempts: int
    """Starts of this chunk, this one included."""
    last_error: str | None
    """Why the previous attempt ended, when it recorded a reason."""


def _time(now: datetime):
    return literal(now, UTCDateTime())


def _complete(done, total):
    """Progress of something finished: all of its items when their count is known, else what was counted."""
    return case((total > 0, total), else_=done)


def load_job(session: Session, job_id: str) -> JobRecord | None:
    job = session.get(Job, job_id)
    if job is None:
        return None
    return JobRecord(
        id=job.id,
        kind=JobKind(job.kind),
        state=JobState(job.state),
        priority=job.priority,
        scene_id=job.scene_id,
        request=dict(job.request),
        depends_on=tuple(job.depends_on or ()),
        stages={stage.name: JobState(stage.state) for stage in job.stages},
    )


def job_states(session: Session, job_ids: Sequence[str]) -> dict[str, JobState]:
    rows = session.execute(select(Job.id, Job.state).where(Job.id.in_(list(job_ids)))).all()
    return {row.id: JobState(row.state) for row in rows}


def job_state(session: Session, job_id: str) -> JobState | None:
    state = session.scalar(select(Job.state).where(Job.id == job_id))
    return None if state is None else JobState(state)


def mark_running(session: Session, job_id: str, stage: str | None, now: datetime) -> bool:
    """Job (and `stage`) running, one more start of its current stage (`Job.attempts`: above 1 means a retry or
    a redelivery); False when the job already finished or was cancelled."""
    values: dict[str, Any] = {
        "state": JobState.running.value,
        "started_at": func.coalesce(Job.started_at, _time(now)),
        "attempts": Job.attempts + 1,
        "error_reason": None,
        "error_message": None,
    }
    if stage is not None:
        values["stage"] = stage
    result = session.execute(update(Job).where(Job.id == job_id, Job.state.in_(ACTIVE)).values(**values))
    if result.rowcount == 0:
        return False
    if stage is not None:
        session.execute(
            update(JobStage)
            .where(JobStage.job_id == job_id, JobStage.name == stage, JobStage.state.in_(ACTIVE))
            .values(state=JobState.running.value, started_at=func.coalesce(JobStage.started_at, _time(now)))
        )
    return True


def set_progress(session: Session, job_id: str, stage: str, done: int, total: int) -> JobState | None:
    """Progress of `stage` and of the job (whatever its state: work that landed after a cancel still counts);
    the job's state, so the caller sees a cancel in the same transaction."""
    session.execute(
        update(JobStage)
        .where(JobStage.job_id == job_id, JobStage.name == stage)
        .values(progress_done=done, progress_total=total)
    )
    state = session.execute(
        update(Job).where(Job.id == job_id).values(progress_done=done, progress_total=total).returning(Job.state)
    ).scalar_one_or_none()
    return None if state is None else JobState(state)


def set_total(session: Session, job_id: str, stage: str, total: int) -> None:
    """The item count of `stage` (and of the job), keeping what is done."""
    session.execute(
        update(JobStage).where(JobStage.job_id == job_id, JobStage.name == stage).values(progress_total=total)
    )
    session.execute(update(Job).where(Job.id == job_id, Job.state.in_(ACTIVE)).values(progress_total=total))


def add_progress(session: Session, job_id: str, stage: str, count: int = 1) -> JobState | None:
    """Add `count` done items to `stage` and to the job; the job's state."""
    session.execute(
        update(JobStage)
        .where(JobStage.job_id == job_id, JobStage.name == stage)
        .values(progress_done=JobStage.progress_done + count)
    )
    state = session.execute(
        update(Job).where(Job.id == job_id).values(progress_done=Job.progress_done + count).returning(Job.state)
    ).scalar_one_or_none()
    return None if state is None else JobState(state)


def finish_stage(session: Session, job_id: str, stage: str | None, next_stage: str | None, now: datetime) -> bool:
    """`stage` succeeded (its progress complete) and the job moves to `next_stage` (whose progress and attempt
    count start from zero); False when another task finished the stage first or the job is no longer running."""
    if stage is not None:
        result = session.execute(
            update(JobStage)
            .where(JobStage.job_id == job_id, JobStage.name == stage, JobStage.state == JobState.running.value)
            .values(
                state=JobState.succeeded.value,
                finished_at=now,
                progress_done=_complete(JobStage.progress_done, JobStage.progress_total),
            )
        )
        if result.rowcount == 0:
            return False
    if next_stage is None:
        return True
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.state == JobState.running.value)
        .values(stage=next_stage, progress_done=0, progress_total=0, attempts=0)
    )
    return result.rowcount == 1


def stage_started_at(session: Session, job_id: str, stage: str) -> datetime | None:
    """When `stage` of the job started (None before it did)."""
    return session.scalar(select(JobStage.started_at).where(JobStage.job_id == job_id, JobStage.name == stage))


def succeed_job(session: Session, job_id: str, now: datetime) -> bool:
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.state == JobState.running.value)
        .values(
            state=JobState.succeeded.value,
            finished_at=now,
            progress_done=_complete(Job.progress_done, Job.progress_total),
        )
    )
    return result.rowcount == 1


def fail_job(session: Session, job_id: str, stage: str | None, reason: str, message: str, now: datetime) -> bool:
    """The job failed with `reason` (a stable name) and `message`; False when it had already finished."""
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.state.in_(ACTIVE))
        .values(state=JobState.failed.value, finished_at=now, error_reason=reason, error_message=message)
    )
    if result.rowcount == 0:
        return False
    stage_filter = [JobStage.job_id == job_id, JobStage.state.in_(ACTIVE)]
    if stage is not None:
        session.execute(
            update(JobStage)
            .where(*stage_filter, JobStage.name == stage)
            .values(state=JobState.failed.value, finished_at=now, error_message=message)
        )
    session.execute(
        update(JobStage).where(*stage_filter).values(state=JobState.cancelled.value, finished_at=now)
    )
    session.execute(
        update(RenderChunk)
        .where(RenderChunk.job_id == job_id, RenderChunk.state == JobState.queued.value)
        .values(state=JobState.cancelled.value, finished_at=now)
    )
    return True


# ---- the render ledger -----------------------------------------------------------------------------------------


def ensure_chunks(
    session: Session, job_id: str, pose_count: int, chunk_size: int, now: datetime | None = None
) -> int:
    """Ledger rows for `pose_count` poses in chunks of `chunk_size` (kept when they exist), their heartbeat `now`;
    the chunk count."""
    existing = set(session.scalars(select(RenderChunk.index).where(RenderChunk.job_id == job_id)))
    count = (pose_count + chunk_size - 1) // chunk_size
    for index in range(count):
        if index not in existing:
            first = index * chunk_size
            count_here = min(chunk_size, pose_count - first)
            session.add(RenderChunk(job_id=job_id, index=index, first_pose=first, pose_count=count_here,
                                    heartbeat_at=now or utcnow()))
    return count


def chunks_in(session: Session, job_id: str, states: Sequence[str]) -> list[int]:
    return list(
        session.scalars(
            select(RenderChunk.index)
            .where(RenderChunk.job_id == job_id, RenderChunk.state.in_(list(states)))
            .order_by(RenderChunk.index)
        )
    )


def unfinished_chunks(session: Session, job_id: str) -> int:
    """Chunks of the job that have not succeeded."""
    return session.scalar(
        select(func.count())
        .select_from(RenderChunk)
        .where(RenderChunk.job_id == job_id, RenderChunk.state != JobState.succeeded.value)
    )


def claim_chunk(
    session: Session, job_id: str, index: int, worker: str, now: datetime, lease_s: float, redelivered: bool = False
) -> ChunkClaim | None:
    """Mark the chunk running for `worker`, one more attempt, its heartbeat now; None unless it was queued, or
    running with a lost worker: its heartbeat older than `lease_s`, or the broker `redelivered` the message (it
    does so only when the consumer that had it is gone). A duplicate message for a chunk another worker is
    rendering gets None, so a chunk has one owner at a time."""
    last_error = session.scalar(
        select(RenderChunk.error_message).where(RenderChunk.job_id == job_id, RenderChunk.index == index)
    )
    lost = or_(RenderChunk.heartbeat_at.is_(None), RenderChunk.heartbeat_at < _time(now - timedelta(seconds=lease_s)))
    claimable = or_(
        RenderChunk.state == JobState.queued.value,
        and_(RenderChunk.state == JobState.running.value, or_(lost, literal(redelivered))),
    )
    row = session.execute(
        update(RenderChunk)
        .where(RenderChunk.job_id == job_id, RenderChunk.index == index, claimable)
        .values(state=JobState.running.value, attempts=RenderChunk.attempts + 1, worker=worker, started_at=now,
                finished_at=None, heartbeat_at=now)
        .returning(RenderChunk.first_pose, RenderChunk.pose_count, RenderChunk.attempts)
    ).one_or_none()
    if row is None:
        return None
    return ChunkClaim(index, row.first_pose, row.pose_count, row.attempts, last_error)


def touch_chunk(session: Session, job_id: str, index: int, worker: str, now: datetime) -> bool:
    """Renew `worker`'s lease on its running chunk; False when the chunk is no longer its own (the reconciler
    handed it to another worker, or the job ended): the caller stops."""
    result = session.execute(
        update(RenderChunk)
        .where(RenderChunk.job_id == job_id, RenderChunk.index == index, RenderChunk.worker == worker,
               RenderChunk.state == JobState.running.value)
        .values(heartbeat_at=now)
    )
    return result.rowcount == 1


def chunk_state(session: Session, job_id: str, index: int) -> JobState | None:
    state = session.scalar(select(RenderChunk.state).where(RenderChunk.job_id == job_id, RenderChunk.index == index))
    return None if state is None else JobState(state)


def end_chunk(
    session: Session, job_id: str, index: int, state: JobState, now: datetime, error: str | None = None,
    worker: str | None = None,
) -> bool:
    """A running chunk succeeded, failed, was cancelled, or (state queued) waits for its retry; with `worker`,
    only while that worker still owns it."""
    conditions = [RenderChunk.job_id == job_id, RenderChunk.index == index, RenderChunk.state == JobState.running.value]
    if worker is not None:
        conditions.append(RenderChunk.worker == worker)
    result = session.execute(
        update(RenderChunk)
        .where(*conditions)
        .values(
            state=state.value,
            finished_at=None if state == JobState.queued else now,
            error_message=error,
            heartbeat_at=now,
        )
    )
    return result.rowcount == 1
