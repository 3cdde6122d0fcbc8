"""The farm's words: job kinds, stages, states and error reasons, each an enum of the strings that are stored.

Every enum is a `str` (a member equals its stored string, and formats as it), so the job store, the JSON the API
answers and the Celery messages keep the same text; the ORM columns are typed with them
(`services.db.models.VocabularyType`).
"""

from __future__ import annotations

from enum import Enum


class Vocabulary(str, Enum):
    """Base of the farm's enums: `enum.StrEnum` behaviour on Python 3.10 too (`str(member)` is its value)."""

    def __str__(self) -> str:
        return str.__str__(self)

    def __format__(self, spec: str) -> str:
        return str.__format__(str.__str__(self), spec)


class JobKind(Vocabulary):
    """Kinds of job in the job store. `validate_scene` jobs are created by scene uploads, not by POST /v1/jobs."""

    validate_scene = "validate_scene"
    nerf_train = "nerf_train"
    poses = "poses"
    render = "render"
    train_regressor = "train_regressor"
    pipeline = "pipeline"


class Stage(Vocabulary):
    """Stages of a job (`job_stages.name`, `jobs.stage`). A `pipeline` job has four (`services.domain.stages`);
    every other kind has the one named after it (`render` for a render job)."""

    validate_scene = "validate_scene"
    nerf_train = "nerf_train"
    poses = "poses"
    render = "render"
    train_regressor = "train_regressor"


class JobState(Vocabulary):
    """State of a job, of one of its stages, and of a render chunk (the same five words)."""

    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


TERMINAL_STATES = frozenset({JobState.succeeded, JobState.failed, JobState.cancelled})
"""States nothing leaves."""
ACTIVE_STATES = (JobState.queued, JobState.running)
"""States a job, a stage or a chunk can still leave."""


class Role(Vocabulary):
    """What an API key may see (`api_keys.role`): a `user` key sees its owner's scenes and jobs only, an `admin`
    key every owner's."""

    user = "user"
    admin = "admin"


class ValidationStatus(Vocabulary):
    """Validation state of an uploaded scene."""

    pending = "pending"
    valid = "valid"
    invalid = "invalid"


class ErrorReason(Vocabulary):
    """Why a job failed or was cancelled (`jobs.error_reason`, the API's `error.reason`): stable machine names."""

    scene_invalid = "scene_invalid"
    """The scene archive or its files cannot be read as a scene."""
    invalid_input = "invalid_input"
    """The request, or an input it names, is not usable (the message names the field)."""
    input_missing = "input_missing"
    """An object or record the job reads no longer exists."""
    dependency_failed = "dependency_failed"
    """A job this one depends on failed, was cancelled or deleted."""
    dispatch_failed = "dispatch_failed"
    """The API could not send the job's first task (the broker was unreachable)."""
    job_finished = "job_finished"
    """A task still ran after its job had finished."""
    chunk_failed = "chunk_failed"
    """A render chunk failed on every attempt, or was started too many times."""
    views_missing = "views_missing"
    """Rendered views are missing from the store when the dataset is written."""
    storage_unavailable = "storage_unavailable"
    """The object store stayed unreachable through every retry."""
    database_unavailable = "database_unavailable"
    """The job store stayed unreachable through every retry."""
    broker_unavailable = "broker_unavailable"
    """The broker stayed unreachable through every retry."""
    worker_lost = "worker_lost"
    """The worker running the job was lost (killed or disconnected) and the work could not be handed on."""
    wall_time_exceeded = "wall_time_exceeded"
    """A stage ran longer than its wall-time limit (`LENS_STAGE_WALL_TIME_S`, `LENS_STAGE_WALL_TIME_LIMITS`)."""
    worker_error = "worker_error"
    """An unexpected error in the worker (its log has the traceback)."""
    scene_deleted = "scene_deleted"
    """The scene was deleted while its validation was queued or running (the job is cancelled)."""
