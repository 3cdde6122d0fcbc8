"""Fixtures of the domain tests: a migrated SQLite job store and a helper that adds a job in any state."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from datetime import timedelta

import pytest
from sqlalchemy import select

from services.db import Database, Job, JobStage, RenderChunk, utcnow
from services.domain.stages import stages_of
from services.domain.vocabulary import JobKind, JobState


@dataclass
class Store:
    db: Database

    def add_job(self, kind: JobKind, state: JobState, stage_state: JobState | None = None) -> str:
        """A job of `kind` in `state`, its stages in `stage_state` (default: the job's state)."""
        with self.db.session() as session:
            job = Job(kind=kind, state=state, request={}, request_hash="",
                      stages=[JobStage(position=i, name=name, state=stage_state or state)
                              for i, name in enumerate(stages_of(kind))])
            session.add(job)
            session.flush()
            return job.id

    def add_chunk(self, job_id: str, state: JobState, heartbeat_age_s: float = 0.0, worker: str = "w1") -> None:
        with self.db.session() as session:
            session.add(RenderChunk(job_id=job_id, index=0, first_pose=0, pose_count=4, state=state, worker=worker,
                                    heartbeat_at=utcnow() - timedelta(seconds=heartbeat_age_s)))

    def rows(self, job_id: str) -> tuple:
        """Every column of the job, its stages and its chunks: what a refused transition must leave alone."""
        with self.db.session() as session:
            job = session.execute(select(Job.__table__).where(Job.id == job_id)).one()
            stages = session.execute(select(JobStage.__table__).where(JobStage.job_id == job_id)
                                     .order_by(JobStage.position)).all()
            chunks = session.execute(select(RenderChunk.__table__).where(RenderChunk.job_id == job_id)).all()
        return tuple(job), [tuple(row) for row in stages], [tuple(row) for row in chunks]

    def states(self, job_id: str) -> tuple[JobState, list[JobState], list[JobState]]:
        with self.db.session() as session:
            job = session.get(Job, job_id)
            return (job.state, [stage.state for stage in job.stages],
                    list(session.scalars(select(RenderChunk.state).where(RenderChunk.job_id == job_id))))


@pytest.fixture
def store(tmp_path) -> Iterator[Store]:
    db = Database(f"sqlite:///{tmp_path / 'lens.db'}")
    db.migrate()
    yield Store(db)
    db.dispose()
