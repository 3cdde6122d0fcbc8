"""Per-owner quotas (LENS_QUOTA_*): running jobs, queued jobs and stored bytes, read from the job store when a job
or a scene is submitted. Past one the request is refused with 429, `Retry-After` and the quota in the error body.

The counts are the owner's, whichever of its keys is used, admins included; scene validation jobs are the farm's
own bookkeeping and count toward neither job quota. Stored bytes are what the job store records: the scenes'
archive bytes and the jobs' artifact bytes (`jobs.artifact_bytes`, counted by the workers when a stage ends).
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from services.api.errors import QuotaExceeded, QuotaIssue
from services.api.tenancy import Principal
from services.db import Job, Scene
from services.domain.vocabulary import JobKind, JobState
from services.settings import Settings


@dataclass(frozen=True)
class Usage:
    """What one owner holds now."""

    running_jobs: int
    queued_jobs: int
    stored_bytes: int


def job_counts(session: Session, owner: str) -> tuple[int, int]:
    """The owner's (running, queued) jobs, validation jobs left out."""
    rows = session.execute(
        select(Job.state, func.count()).where(
            Job.owner == owner,
            Job.kind != JobKind.validate_scene.value,
            Job.state.in_([JobState.running.value, JobState.queued.value]),
        ).group_by(Job.state)
    ).all()
    counts = {JobState(state): count for state, count in rows}
    return counts.get(JobState.running, 0), counts.get(JobState.queued, 0)


def stored_bytes(session: Session, owner: str) -> int:
    """The owner's scene archives and job artifacts, bytes, as the job store records them."""
    scenes = session.scalar(select(func.coalesce(func.sum(Scene.archive_bytes), 0)).where(Scene.owner == owner))
    jobs = session.scalar(select(func.coalesce(func.sum(Job.artifact_bytes), 0)).where(Job.owner == owner))
    return int(scenes or 0) + int(jobs or 0)


def usage(session: Session, owner: str) -> Usage:
    running, queued = job_counts(session, owner)
    return Usage(running_jobs=running, queued_jobs=queued, stored_bytes=stored_bytes(session, owner))


def _exceeded(settings: Settings, principal: Principal, name: str, limit: int, used: int, what: str) -> QuotaExceeded:
    setting = f"LENS_QUOTA_{name.upper()}"
    return QuotaExceeded(
        QuotaIssue(name=name, limit=limit, used=used, setting=setting),
        f"quota {name}: owner {principal.owner!r} has {what}; the quota is {limit} ({setting})",
        settings.quota_retry_after_s,
    )


def check_new_job(session: Session, principal: Principal, settings: Settings) -> None:
    """429 when the owner may not submit another job now (running jobs, queued jobs, stored bytes)."""
    held = usage(session, principal.owner)
    if held.running_jobs >= settings.quota_running_jobs:
        raise _exceeded(settings, principal, "running_jobs", settings.quota_running_jobs, held.running_jobs,
                        f"{held.running_jobs} jobs running")
    if held.queued_jobs >= settings.quota_queued_jobs:
        raise _exceeded(settings, principal, "queued_jobs", settings.quota_queued_jobs, held.queued_jobs,
                        f"{held.queued_jobs} jobs queued")
    if held.stored_bytes >= settings.quota_stored_bytes:
        raise _exceeded(settings, principal, "stored_bytes", settings.quota_stored_bytes, held.stored_bytes,
                        f"{held.stored_bytes} bytes stored")


def check_new_bytes(session: Session, principal: Principal, settings: Settings, adding: int) -> None:
    """429 when storing `adding` more bytes would take the owner past its stored-bytes quota."""
    held = stored_bytes(session, principal.owner)
    if held + adding > settings.quota_stored_bytes:
        raise _exceeded(settings, principal, "stored_bytes", settings.quota_stored_bytes, held,
                        f"{held} bytes stored and this adds {adding}")
