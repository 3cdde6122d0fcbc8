"""What tasks read and count in the job store: the job record, states, progress and the render ledger's rows.

State transitions (job, stage and chunk) are `services.domain.states`, named here too so that a task finds every
job-store call in one module. Functions take an open session; the caller commits.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import case, func, select, update
from sqlalchemy.orm import Session

from services.db import Job, JobStage, RenderChunk, utcnow
from services.domain.states import (
    ChunkClaim,
    claim_chunk,
    end_chunk,
    fail_job,
    finish_stage,
    latest_dataset_version,
    mark_running,
    succeed_job,
    touch_chunk,
    touch_stage,
    version_chunk,
)
from services.domain.vocabulary import ACTIVE_STATES, JobKind, JobState

__all__ = [
    "ACTIVE",
    "ChunkClaim",
    "JobRecord",
    "VersionedChunk",
    "add_progress",
    "chunk_state",
    "chunks_in",
    "claim_chunk",
    "end_chunk",
    "ensure_chunks",
    "record_artifact_bytes",
    "fail_job",
    "finish_stage",
    "job_state",
    "job_states",
    "load_job",
    "mark_running",
    "set_progress",
    "set_total",
    "stage_started_at",
    "succeed_job",
    "touch_chunk",
    "touch_stage",
    "unfinished_chunks",
    "version_chunk",
    "versioned_chunks",
    "ledger_size",
    "latest_dataset_version",
    "last_chunk_finished_at",
    "stage_state",
]

ACTIVE = tuple(state.value for state in ACTIVE_STATES)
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


def _if_current(stage: str, value, column):
    """`value` where `stage` is the job's current stage, else the column unchanged: the job's progress is its current
    stage's (a streaming pipeline's trainer runs beside the render stage, which stays current until it ends)."""
    return case((Job.stage == stage, value), else_=column)


def set_progress(session: Session, job_id: str, stage: str, done: int, total: int) -> JobState | None:
    """Progress of `stage` and, while it is the job's current stage, of the job (whatever its state: work that
    landed after a cancel still counts); the job's state, so the caller sees a cancel in the same transaction. The
    job row is written first, as every transition does (`services.domain.states`): the same lock order, so a cancel
    and a progress report never deadlock."""
    state = session.execute(
        update(Job).where(Job.id == job_id)
        .values(progress_done=_if_current(stage, done, Job.progress_done),
                progress_total=_if_current(stage, total, Job.progress_total))
        .returning(Job.state)
    ).scalar_one_or_none()
    session.execute(
        update(JobStage)
        .where(JobStage.job_id == job_id, JobStage.name == stage)
        .values(progress_done=done, progress_total=total)
    )
    return None if state is None else JobState(state)


def set_total(session: Session, job_id: str, stage: str, total: int) -> None:
    """The item count of `stage` (and of the job), keeping what is done (the job row first, as in set_progress)."""
    session.execute(update(Job).where(Job.id == job_id, Job.state.in_(ACTIVE))
                    .values(progress_total=_if_current(stage, total, Job.progress_total)))
    session.execute(
        update(JobStage).where(JobStage.job_id == job_id, JobStage.name == stage).values(progress_total=total)
    )


def add_progress(session: Session, job_id: str, stage: str, count: int = 1) -> JobState | None:
    """Add `count` done items to `stage` and to the job (the job row first, as in set_progress); the job's state."""
    state = session.execute(
        update(Job).where(Job.id == job_id)
        .values(progress_done=_if_current(stage, Job.progress_done + count, Job.progress_done)).returning(Job.state)
    ).scalar_one_or_none()
    session.execute(
        update(JobStage)
        .where(JobStage.job_id == job_id, JobStage.name == stage)
        .values(progress_done=JobStage.progress_done + count)
    )
    return None if state is None else JobState(state)


def record_artifact_bytes(session: Session, job_id: str, size: int) -> None:
    """The bytes now stored under the job's prefix (its owner's stored-bytes quota reads them)."""
    session.execute(update(Job).where(Job.id == job_id).values(artifact_bytes=size))


def stage_started_at(session: Session, job_id: str, stage: str) -> datetime | None:
    """When `stage` of the job started (None before it did)."""
    return session.scalar(select(JobStage.started_at).where(JobStage.job_id == job_id, JobStage.name == stage))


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


def chunk_state(session: Session, job_id: str, index: int) -> JobState | None:
    state = session.scalar(select(RenderChunk.state).where(RenderChunk.job_id == job_id, RenderChunk.index == index))
    return None if state is None else JobState(state)


@dataclass(frozen=True)
class VersionedChunk:
    """A finalised chunk of a streaming job's dataset."""

    index: int
    first_pose: int
    pose_count: int
    version: int
    """The dataset version that first listed it."""


def versioned_chunks(session: Session, job_id: str, up_to: int) -> list[VersionedChunk]:
    """The chunks of dataset version `up_to`: every chunk whose version is at most that, by version."""
    rows = session.execute(
        select(RenderChunk.index, RenderChunk.first_pose, RenderChunk.pose_count, RenderChunk.dataset_version)
        .where(RenderChunk.job_id == job_id, RenderChunk.dataset_version.is_not(None),
               RenderChunk.dataset_version <= up_to)
        .order_by(RenderChunk.dataset_version)
    ).all()
    return [VersionedChunk(*row) for row in rows]


@dataclass(frozen=True)
class LedgerSize:
    chunks: int
    views: int


def ledger_size(session: Session, job_id: str) -> LedgerSize:
    """The chunks of the job's render ledger and the views they hold."""
    chunks, views = session.execute(
        select(func.count(), func.coalesce(func.sum(RenderChunk.pose_count), 0)).where(RenderChunk.job_id == job_id)
    ).one()
    return LedgerSize(int(chunks), int(views))


def last_chunk_finished_at(session: Session, job_id: str) -> datetime | None:
    """When the job's last succeeded chunk finished (its last view landed)."""
    return session.scalar(select(func.max(RenderChunk.finished_at)).where(
        RenderChunk.job_id == job_id, RenderChunk.state == JobState.succeeded.value))


def stage_state(session: Session, job_id: str, stage: str) -> JobState | None:
    state = session.scalar(select(JobStage.state).where(JobStage.job_id == job_id, JobStage.name == stage))
    return None if state is None else JobState(state)
