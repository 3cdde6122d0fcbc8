"""Job store tables (SQLAlchemy 2): API keys, scenes, jobs, job stages, the dispatch outbox and the render chunk
ledger."""

from __future__ import annotations

import uuid
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from services.domain.vocabulary import ErrorReason, JobKind, JobState, Role, Stage, ValidationStatus, Vocabulary


def new_id() -> str:
    """A fresh random id (UUID4, canonical text)."""
    return str(uuid.uuid4())


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


class UTCDateTime(TypeDecorator):
    """Timezone-aware UTC datetimes on every backend (SQLite keeps no zone, so it is restored on read)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"{value!r}: naive datetime; the job store keeps UTC-aware times")
        value = value.astimezone(timezone.utc)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=timezone.utc) if value.tzinfo is None else value.astimezone(timezone.utc)


class VocabularyType(TypeDecorator):
    """A column of one of the farm's enums (`services.domain.vocabulary`), stored as its string in a VARCHAR of
    `length`: the rows keep the same text, reads give the enum member, and a write of a word outside the enum is
    refused (ValueError naming the column's enum)."""

    impl = String
    cache_ok = True

    def __init__(self, enum: type[Vocabulary], length: int) -> None:
        super().__init__(length)
        self.enum = enum

    def process_bind_param(self, value: str | None, dialect) -> str | None:
        if value is None:
            return None
        try:
            return self.enum(value).value
        except ValueError:
            words = ", ".join(member.value for member in self.enum)
            raise ValueError(f"{value!r} is not a {self.enum.__name__} (one of {words})") from None

    def process_result_value(self, value: str | None, dialect) -> Vocabulary | None:
        return None if value is None else self.enum(value)


class Base(DeclarativeBase):
    type_annotation_map = {datetime: UTCDateTime, dict[str, Any]: JSON, list[Any]: JSON}


NO_OWNER = ""
"""The owner of scenes and jobs recorded before owners existed without a key to inherit one from: no key's owner
is empty, so only admin keys see them."""
OWNER_LENGTH = 200


class ApiKey(Base):
    """An API key; only its HMAC-SHA256 is stored. Several keys may share one owner (the principal that scenes
    and jobs belong to)."""

    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(200))
    prefix: Mapped[str] = mapped_column(String(16))
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    owner: Mapped[str] = mapped_column(String(OWNER_LENGTH), server_default=NO_OWNER)
    """The principal the key acts for: what it creates is the owner's, and a `user` key sees only that."""
    role: Mapped[Role] = mapped_column(VocabularyType(Role, 16), default=Role.user, server_default=Role.user.value)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(default=None)


class Scene(Base):
    """An uploaded scene archive and, once its validation job ran, its summary."""

    __tablename__ = "scenes"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    name: Mapped[str] = mapped_column(String(200))
    format: Mapped[str] = mapped_column(String(32))
    root: Mapped[str] = mapped_column(String(1024), default="")
    archive_key: Mapped[str] = mapped_column(String(1024))
    archive_kind: Mapped[str] = mapped_column(String(8))
    archive_bytes: Mapped[int] = mapped_column(BigInteger)
    archive_members: Mapped[int] = mapped_column(Integer)
    source_uri: Mapped[str | None] = mapped_column(String(2048), default=None)
    api_key_id: Mapped[str | None] = mapped_column(ForeignKey("api_keys.id", ondelete="SET NULL"), default=None)
    owner: Mapped[str] = mapped_column(String(OWNER_LENGTH), default=NO_OWNER, server_default=NO_OWNER)
    """The owner of the key that uploaded the scene (kept when that key is revoked or deleted)."""
    validation_status: Mapped[ValidationStatus] = mapped_column(
        VocabularyType(ValidationStatus, 16), default=ValidationStatus.pending
    )
    validation_error: Mapped[str | None] = mapped_column(Text, default=None)
    validation_job_id: Mapped[str | None] = mapped_column(String(36), default=None)
    frames: Mapped[int | None] = mapped_column(Integer, default=None)
    split_sizes: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    bounds: Mapped[dict[str, Any] | None] = mapped_column(default=None)
    metric_scale: Mapped[float | None] = mapped_column(default=None)
    validated_at: Mapped[datetime | None] = mapped_column(default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)

    __table_args__ = (Index("ix_scenes_created", "created_at"), Index("ix_scenes_owner", "owner", "created_at"))


class Job(Base):
    """A unit of farm work and its status. The request body is kept as validated JSON."""

    __tablename__ = "jobs"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    kind: Mapped[JobKind] = mapped_column(VocabularyType(JobKind, 32))
    state: Mapped[JobState] = mapped_column(VocabularyType(JobState, 16), default=JobState.queued)
    priority: Mapped[int] = mapped_column(Integer, default=5)
    scene_id: Mapped[str | None] = mapped_column(ForeignKey("scenes.id", ondelete="SET NULL"), default=None)
    depends_on: Mapped[list[Any]] = mapped_column(default=list)
    request: Mapped[dict[str, Any]] = mapped_column()
    request_hash: Mapped[str] = mapped_column(String(64))
    idempotency_key: Mapped[str | None] = mapped_column(String(255), default=None)
    api_key_id: Mapped[str | None] = mapped_column(ForeignKey("api_keys.id", ondelete="SET NULL"), default=None)
    owner: Mapped[str] = mapped_column(String(OWNER_LENGTH), default=NO_OWNER, server_default=NO_OWNER)
    """The owner of the key that submitted the job (a scene's validation job: the scene's owner)."""
    artifact_bytes: Mapped[int] = mapped_column(BigInteger, default=0, server_default="0")
    """Bytes stored under `jobs/{id}/`, as counted when the job's last stage ended (the stored-bytes quota)."""
    stage: Mapped[Stage | None] = mapped_column(VocabularyType(Stage, 64), default=None)
    progress_done: Mapped[int] = mapped_column(BigInteger, default=0)
    progress_total: Mapped[int] = mapped_column(BigInteger, default=0)
    error_reason: Mapped[ErrorReason | None] = mapped_column(VocabularyType(ErrorReason, 64), default=None)
    error_message: Mapped[str | None] = mapped_column(Text, default=None)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    dispatched_at: Mapped[datetime | None] = mapped_column(default=None)
    started_at: Mapped[datetime | None] = mapped_column(default=None)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)

    stages: Mapped[list[JobStage]] = relationship(
        back_populates="job", order_by="JobStage.position", cascade="all, delete-orphan", lazy="selectin"
    )

    __table_args__ = (
        UniqueConstraint("api_key_id", "idempotency_key", name="uq_jobs_idempotency"),
        Index("ix_jobs_state_kind", "state", "kind"),
        Index("ix_jobs_scene", "scene_id"),
        Index("ix_jobs_created", "created_at"),
        Index("ix_jobs_owner_state", "owner", "state"),
    )


class JobStage(Base):
    """One stage of a job (a `pipeline` has four; other kinds one), with its own progress and timings."""

    __tablename__ = "job_stages"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    position: Mapped[int] = mapped_column(Integer)
    name: Mapped[Stage] = mapped_column(VocabularyType(Stage, 64))
    state: Mapped[JobState] = mapped_column(VocabularyType(JobState, 16), default=JobState.queued)
    progress_done: Mapped[int] = mapped_column(BigInteger, default=0)
    progress_total: Mapped[int] = mapped_column(BigInteger, default=0)
    started_at: Mapped[datetime | None] = mapped_column(default=None)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)
    error_message: Mapped[str | None] = mapped_column(Text, default=None)
    worker: Mapped[str | None] = mapped_column(String(255), default=None)
    """The worker process that started the stage last (None before it started, or once it was handed on)."""
    heartbeat_at: Mapped[datetime | None] = mapped_column(default=None)
    """The stage's lease: set when it starts and renewed by its worker while the task runs (`workers.leases`). A
    running stage whose heartbeat is older than `LENS_STAGE_LEASE_S` lost its worker (the reconciler re-sends it)."""

    job: Mapped[Job] = relationship(back_populates="stages")

    __table_args__ = (UniqueConstraint("job_id", "position", name="uq_job_stages_position"),)


class RenderChunk(Base):
    """The render ledger: one row per chunk of poses of a render job; workers claim and complete rows."""

    __tablename__ = "render_chunks"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    index: Mapped[int] = mapped_column(Integer)
    first_pose: Mapped[int] = mapped_column(Integer)
    pose_count: Mapped[int] = mapped_column(Integer)
    state: Mapped[JobState] = mapped_column(VocabularyType(JobState, 16), default=JobState.queued)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    worker: Mapped[str | None] = mapped_column(String(255), default=None)
    started_at: Mapped[datetime | None] = mapped_column(default=None)
    finished_at: Mapped[datetime | None] = mapped_column(default=None)
    error_message: Mapped[str | None] = mapped_column(Text, default=None)
    heartbeat_at: Mapped[datetime | None] = mapped_column(default=None)
    """Last sign of life: planned or re-sent while queued; claimed or a view stored while running. A running
    chunk whose heartbeat is older than the lease lost its worker (the reconciler hands it on)."""
    dataset_version: Mapped[int | None] = mapped_column(Integer, default=None)
    """The dataset version that first listed the chunk (a streaming pipeline: 1, 2, ... in the order chunks were
    finalised, given once per chunk whoever rendered it; NULL: not finalised, or not a streaming job)."""

    __table_args__ = (UniqueConstraint("job_id", "index", name="uq_render_chunks_index"),)


class DispatchRecord(Base):
    """The transactional outbox: a task to send to the broker, written in the transaction that creates its job.

    The API sends it after the commit and marks it sent; when the broker could not take it, the reconciler sends it
    later (`next_attempt_at`, backing off), so a committed job always reaches the broker once the broker is up."""

    __tablename__ = "dispatch_outbox"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    task: Mapped[str] = mapped_column(String(64))
    """The Celery task name (`services.domain.stages.TaskName`)."""
    task_id: Mapped[str] = mapped_column(String(255))
    payload: Mapped[dict[str, Any]] = mapped_column()
    """The task's keyword arguments (ids only, `services.contracts`)."""
    priority: Mapped[int] = mapped_column(Integer, default=5)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    """Sends that failed so far."""
    last_error: Mapped[str | None] = mapped_column(Text, default=None)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    next_attempt_at: Mapped[datetime] = mapped_column(default=utcnow)
    """The reconciler sends an unsent record from this time on."""
    sent_at: Mapped[datetime | None] = mapped_column(default=None)
    """When the broker took the task; None while it is still to be sent."""

    __table_args__ = (Index("ix_dispatch_outbox_unsent", "sent_at", "next_attempt_at"),
                      Index("ix_dispatch_outbox_job", "job_id"))
