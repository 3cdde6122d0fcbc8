"""The job state machine: every allowed transition of a job, a stage and a render chunk in one table each, and
the functions that perform them. The API routes, the workers and the reconciler write states only through these.

Each function is one conditional UPDATE guarded by the transition's from-states (`WHERE state IN ...`), so a
concurrent cancel from the API is never overwritten, a redelivered task cannot finish a stage twice, and exactly
one of several racing finalisers wins (its UPDATE reports one row). A forbidden transition writes nothing and
returns False. Functions take an open session; the caller commits.

    job, stage   queued --start--> running --succeed--> succeeded
                 queued | running --fail--> failed,  --cancel--> cancelled
                 running --start--> running (a retry or a redelivery: one more attempt)
    stage        running --requeue--> queued (its lease lapsed: its worker is lost; the reconciler sends it again)
    chunk        queued --claim--> running (running too, once its worker is lost) --succeed--> succeeded
                 running --fail--> failed,  --requeue--> queued (its retry),  queued | running --cancel--> cancelled
                 succeeded: given its job's next dataset version once (a streaming pipeline, `version_chunk`)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timedelta
from types import MappingProxyType
from typing import Any

from sqlalchemy import and_, case, func, literal, or_, select, update
from sqlalchemy.orm import Session

from services.db.models import Job, JobStage, RenderChunk, UTCDateTime
from services.domain.vocabulary import ErrorReason, JobState, Vocabulary

queued, running, succeeded, failed, cancelled = (JobState.queued, JobState.running, JobState.succeeded,
                                                 JobState.failed, JobState.cancelled)


class Transition(Vocabulary):
    """What happens to a job, a stage or a render chunk."""

    start = "start"
    succeed = "succeed"
    fail = "fail"
    cancel = "cancel"
    claim = "claim"
    requeue = "requeue"


@dataclass(frozen=True)
class Move:
    """A transition: the states it may leave and the state it enters."""

    sources: frozenset[JobState]
    target: JobState


def _table(moves: dict[Transition, tuple[tuple[JobState, ...], JobState]]) -> Mapping[Transition, Move]:
    return MappingProxyType({name: Move(frozenset(sources), target) for name, (sources, target) in moves.items()})


JOB_TRANSITIONS = _table({
    Transition.start: ((queued, running), running),
    Transition.succeed: ((running,), succeeded),
    Transition.fail: ((queued, running), failed),
    Transition.cancel: ((queued, running), cancelled),
})
"""A job's transitions."""
STAGE_TRANSITIONS = _table({
    Transition.start: ((queued, running), running),
    Transition.succeed: ((running,), succeeded),
    Transition.fail: ((queued, running), failed),
    Transition.cancel: ((queued, running), cancelled),
    Transition.requeue: ((running,), queued),
})
"""A stage's transitions (`job_stages`). Requeueing a running stage also needs its lease lapsed."""
CHUNK_TRANSITIONS = _table({
    Transition.claim: ((queued, running), running),
    Transition.succeed: ((running,), succeeded),
    Transition.fail: ((running,), failed),
    Transition.cancel: ((queued, running), cancelled),
    Transition.requeue: ((running,), queued),
})
"""A render chunk's transitions (`render_chunks`). Claiming a running chunk also needs its worker lost."""


def allowed(table: Mapping[Transition, Move], source: JobState, target: JobState) -> bool:
    """Whether some transition of `table` leads from `source` to `target`."""
    return any(source in move.sources and move.target == target for move in table.values())


def _sources(table: Mapping[Transition, Move], transition: Transition, within=None) -> list[str]:
    """The from-states of `transition` (only those also `within`, when given), as stored strings."""
    sources = table[transition].sources
    if within is not None:
        sources = sources & frozenset(within)
    return sorted(state.value for state in sources)


def _time(now: datetime):
    return literal(now, UTCDateTime())


def _complete(done, total):
    """Progress of something finished: all of its items when their count is known, else what was counted."""
    return case((total > 0, total), else_=done)


# ---- jobs and stages ---------------------------------------------------------------------------------------------


def _lock_job(session: Session, job_id: str) -> None:
    """Lock the job's row before one of its stages' (PostgreSQL; SQLite locks the whole file): every function here
    that writes both writes the job first, so two of them racing (a cancel and a stage's end) never deadlock."""
    session.execute(select(Job.id).where(Job.id == job_id).with_for_update())


def _move_stage(session: Session, job_id: str, stage: str, transition: Transition, *conditions,
                **values: Any) -> bool:
    """The guarded UPDATE of the job's stage named `stage` along `transition` (and `conditions`, when given); False
    when it was in no source state of the transition (nothing written)."""
    result = session.execute(
        update(JobStage)
        .where(JobStage.job_id == job_id, JobStage.name == stage,
               JobStage.state.in_(_sources(STAGE_TRANSITIONS, transition)), *conditions)
        .values(**values)
    )
    return result.rowcount > 0


def mark_running(session: Session, job_id: str, stage: str | None, now: datetime, worker: str | None = None,
                 current: bool = True) -> bool:
    """start: job (and `stage`) running, one more start of its current stage (`Job.attempts`: above 1 means a
    retry or a redelivery); the stage's lease starts (its `worker`, its heartbeat now). current False: the stage
    starts beside the job's current stage (a streaming pipeline's trainer beside rendering), which stays current
    and keeps its attempt count. False when the job already finished or was cancelled."""
    values: dict[str, Any] = {
        "state": running,
        "started_at": func.coalesce(Job.started_at, _time(now)),
        "error_reason": None,
        "error_message": None,
    }
    if current:
        values["attempts"] = Job.attempts + 1
    if stage is not None and current:
        values["stage"] = stage
    start = _sources(JOB_TRANSITIONS, Transition.start)
    result = session.execute(update(Job).where(Job.id == job_id, Job.state.in_(start)).values(**values))
    if result.rowcount == 0:
        return False
    if stage is not None:
        _move_stage(session, job_id, stage, Transition.start, state=running,
                    started_at=func.coalesce(JobStage.started_at, _time(now)), worker=worker, heartbeat_at=now)
    return True


def finish_stage(session: Session, job_id: str, stage: str | None, next_stage: str | None, now: datetime) -> bool:
    """succeed `stage` (its progress complete) and move the running job to `next_stage` (whose progress and attempt
    count start from zero); False when another task finished the stage first or the job is no longer running."""
    _lock_job(session, job_id)
    if stage is not None:
        if not _move_stage(session, job_id, stage, Transition.succeed, state=succeeded, finished_at=now,
                           progress_done=_complete(JobStage.progress_done, JobStage.progress_total)):
            return False
    if next_stage is None:
        return True
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.state == running)
        .values(stage=next_stage, progress_done=0, progress_total=0, attempts=0)
    )
    return result.rowcount == 1


def succeed_job(session: Session, job_id: str, now: datetime) -> bool:
    """succeed: the running job is done (its progress complete); False when it is not running."""
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.state.in_(_sources(JOB_TRANSITIONS, Transition.succeed)))
        .values(state=succeeded, finished_at=now, progress_done=_complete(Job.progress_done, Job.progress_total))
    )
    return result.rowcount == 1


def _end_stages_and_chunks(session: Session, job_id: str, now: datetime) -> None:
    """A job ended: its stages still active are cancelled, and so are its queued render chunks (a running chunk
    sees the job's state at its next view and ends itself)."""
    session.execute(
        update(JobStage)
        .where(JobStage.job_id == job_id, JobStage.state.in_(_sources(STAGE_TRANSITIONS, Transition.cancel)))
        .values(state=cancelled, finished_at=func.coalesce(JobStage.finished_at, _time(now)))
    )
    session.execute(
        update(RenderChunk)
        .where(RenderChunk.job_id == job_id, RenderChunk.state.in_(
            _sources(CHUNK_TRANSITIONS, Transition.cancel, within=(queued,))))
        .values(state=cancelled, finished_at=now)
    )


def fail_job(session: Session, job_id: str, stage: str | None, reason: ErrorReason | str, message: str,
             now: datetime) -> bool:
    """fail: the job failed with `reason` (a stable name) and `message`, and so did `stage`; its other active
    stages and its queued chunks are cancelled. False when the job had already finished."""
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.state.in_(_sources(JOB_TRANSITIONS, Transition.fail)))
        .values(state=failed, finished_at=now, error_reason=ErrorReason(reason), error_message=message)
    )
    if result.rowcount == 0:
        return False
    if stage is not None:
        _move_stage(session, job_id, stage, Transition.fail, state=failed, finished_at=now, error_message=message)
    _end_stages_and_chunks(session, job_id, now)
    return True


def cancel_job(session: Session, job_id: str, now: datetime, reason: ErrorReason | None = None) -> bool:
    """cancel: the job (with `reason`, when given), its active stages and its queued render chunks are
    cancelled; False when the job had already finished."""
    values: dict[str, Any] = {"state": cancelled, "finished_at": now}
    if reason is not None:
        values["error_reason"] = ErrorReason(reason)
    result = session.execute(
        update(Job).where(Job.id == job_id, Job.state.in_(_sources(JOB_TRANSITIONS, Transition.cancel)))
        .values(**values)
    )
    if result.rowcount == 0:
        return False
    _end_stages_and_chunks(session, job_id, now)
    return True


def touch_stage(session: Session, job_id: str, stage: str, worker: str, now: datetime) -> bool:
    """Renew `worker`'s lease on the running `stage`; False when the stage is no longer its own (it ended, or the
    reconciler handed it on after its lease lapsed)."""
    result = session.execute(
        update(JobStage)
        .where(JobStage.job_id == job_id, JobStage.name == stage, JobStage.worker == worker,
               JobStage.state == running)
        .values(heartbeat_at=now)
    )
    return result.rowcount == 1


def end_lost_stage(session: Session, job_id: str, stage: str, state: JobState, cutoff: datetime, now: datetime,
                   error: str) -> bool:
    """The reconciler's move of a running stage whose heartbeat is older than `cutoff` (its worker is lost): back to
    queued (`state` queued: requeue, to be sent again) or failed (past the attempt cap; the caller then fails the
    job), `error` saying why. A stage with no heartbeat (started before stages had leases) is left alone. Only one of
    several reconcilers wins it (the row must still be stale)."""
    transition = Transition.requeue if JobState(state) == queued else Transition.fail
    values: dict[str, Any] = {"state": STAGE_TRANSITIONS[transition].target, "heartbeat_at": now,
                              "error_message": error, "worker": None}
    if transition == Transition.fail:
        values["finished_at"] = now
    _lock_job(session, job_id)
    return _move_stage(session, job_id, stage, transition, JobStage.state == running,
                       JobStage.heartbeat_at.is_not(None), JobStage.heartbeat_at < _time(cutoff), **values)


def fail_overdue_stage(session: Session, job_id: str, stage: str, started_before: datetime, message: str,
                       now: datetime) -> bool:
    """fail: the job's running `stage` started before `started_before` (it is past its wall-time limit), so it and
    the job fail with `wall_time_exceeded`; False when the stage is no longer running or started later."""
    _lock_job(session, job_id)
    if not _move_stage(session, job_id, stage, Transition.fail, JobStage.state == running,
                       JobStage.started_at < _time(started_before),
                       state=failed, finished_at=now, error_message=message):
        return False
    return fail_job(session, job_id, stage, ErrorReason.wall_time_exceeded, message, now)


# ---- the render ledger -------------------------------------------------------------------------------------------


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


def claim_chunk(
    session: Session, job_id: str, index: int, worker: str, now: datetime, lease_s: float, redelivered: bool = False
) -> ChunkClaim | None:
    """claim: mark the chunk running for `worker`, one more attempt, its heartbeat now; None unless it was queued,
    or running with a lost worker: its heartbeat older than `lease_s`, or the broker `redelivered` the message (it
    does so only when the consumer that had it is gone). A duplicate message for a chunk another worker is
    rendering gets None, so a chunk has one owner at a time."""
    last_error = session.scalar(
        select(RenderChunk.error_message).where(RenderChunk.job_id == job_id, RenderChunk.index == index)
    )
    lost = or_(RenderChunk.heartbeat_at.is_(None), RenderChunk.heartbeat_at < _time(now - timedelta(seconds=lease_s)))
    claimable = or_(
        RenderChunk.state.in_(_sources(CHUNK_TRANSITIONS, Transition.claim, within=(queued,))),
        and_(RenderChunk.state.in_(_sources(CHUNK_TRANSITIONS, Transition.claim, within=(running,))),
             or_(lost, literal(redelivered))),
    )
    row = session.execute(
        update(RenderChunk)
        .where(RenderChunk.job_id == job_id, RenderChunk.index == index, claimable)
        .values(state=running, attempts=RenderChunk.attempts + 1, worker=worker, started_at=now,
                finished_at=None, heartbeat_at=now)
        .returning(RenderChunk.first_pose, RenderChunk.pose_count, RenderChunk.attempts)
    ).one_or_none()
    if row is None:
        return None
    return ChunkClaim(index, row.first_pose, row.pose_count, row.attempts, last_error)


_CHUNK_ENDS = {succeeded: Transition.succeed, failed: Transition.fail, cancelled: Transition.cancel,
               queued: Transition.requeue}


def end_chunk(
    session: Session, job_id: str, index: int, state: JobState, now: datetime, error: str | None = None,
    worker: str | None = None,
) -> bool:
    """A running chunk succeeded, failed, was cancelled, or (state queued) waits for its retry; with `worker`,
    only while that worker still owns it."""
    transition = _CHUNK_ENDS[JobState(state)]
    conditions = [RenderChunk.job_id == job_id, RenderChunk.index == index,
                  RenderChunk.state.in_(_sources(CHUNK_TRANSITIONS, transition, within=(running,)))]
    if worker is not None:
        conditions.append(RenderChunk.worker == worker)
    result = session.execute(
        update(RenderChunk)
        .where(*conditions)
        .values(
            state=CHUNK_TRANSITIONS[transition].target,
            finished_at=None if state == queued else now,
            error_message=error,
            heartbeat_at=now,
        )
    )
    return result.rowcount == 1


def latest_dataset_version(session: Session, job_id: str) -> int | None:
    """The newest dataset version given to a chunk of the job (None: none yet, or the job does not stream)."""
    return session.scalar(select(func.max(RenderChunk.dataset_version)).where(RenderChunk.job_id == job_id))


def version_chunk(session: Session, job_id: str, index: int) -> int | None:
    """A succeeded chunk of a streaming job gets its job's next dataset version, once: a chunk that has one keeps
    it (its re-render after a lost worker, a redelivered finaliser). The chunk's version; None while the chunk has
    not succeeded. The job's row is locked first (as every transition here), so two chunks finalised at once get
    two versions."""
    _lock_job(session, job_id)
    row = session.execute(
        select(RenderChunk.state, RenderChunk.dataset_version)
        .where(RenderChunk.job_id == job_id, RenderChunk.index == index)
    ).one_or_none()
    if row is None or row.state != succeeded:
        return None
    if row.dataset_version is not None:
        return row.dataset_version
    version = (latest_dataset_version(session, job_id) or 0) + 1
    session.execute(
        update(RenderChunk)
        .where(RenderChunk.job_id == job_id, RenderChunk.index == index, RenderChunk.dataset_version.is_(None))
        .values(dataset_version=version)
    )
    return version


def stale(column, cutoff: datetime):
    """`column` is NULL or older than `cutoff`."""
    return or_(column.is_(None), column < cutoff)


def end_lost_chunk(session: Session, job_id: str, index: int, state: JobState, cutoff: datetime, now: datetime,
                   error: str) -> bool:
    """The reconciler's move of a running chunk whose heartbeat is older than `cutoff` (its worker is lost): back
    to queued (`state` queued), failed, or cancelled (its job ended), with `error` saying why. Only one of several
    reconcilers wins it (the row must still be stale)."""
    transition = _CHUNK_ENDS[JobState(state)]
    result = session.execute(
        update(RenderChunk)
        .where(RenderChunk.job_id == job_id, RenderChunk.index == index,
               RenderChunk.state.in_(_sources(CHUNK_TRANSITIONS, transition, within=(running,))),
               stale(RenderChunk.heartbeat_at, cutoff))
        .values(state=CHUNK_TRANSITIONS[transition].target, heartbeat_at=now, error_message=error,
                **({} if state == queued else {"finished_at": now}))
    )
    return result.rowcount == 1


def touch_chunk(session: Session, job_id: str, index: int, worker: str, now: datetime) -> bool:
    """Renew `worker`'s lease on its running chunk; False when the chunk is no longer its own (the reconciler
    handed it to another worker, or the job ended): the caller stops."""
    result = session.execute(
        update(RenderChunk)
        .where(RenderChunk.job_id == job_id, RenderChunk.index == index, RenderChunk.worker == worker,
               RenderChunk.state == running)
        .values(heartbeat_at=now)
    )
    return result.rowcount == 1


def touch_stale_queued_chunk(session: Session, job_id: str, index: int, cutoff: datetime, now: datetime) -> bool:
    """The reconciler's claim on a queued chunk last sent before `cutoff` (its message is missing): its heartbeat
    becomes now, so one reconciler of several sends it again. No state changes."""
    result = session.execute(
        update(RenderChunk)
        .where(RenderChunk.job_id == job_id, RenderChunk.index == index, RenderChunk.state == queued,
               stale(RenderChunk.heartbeat_at, cutoff))
        .values(heartbeat_at=now)
    )
    return result.rowcount == 1
