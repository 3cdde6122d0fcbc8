"""What crosses the broker: stable task names, queue names and the payloads (ids only). Torch-free.

The API sends these tasks by name (`services.dispatch`); the workers register functions under the same
names and validate their keyword arguments with the payload models here.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

try:
    from enum import StrEnum  # novermin (the fallback below serves 3.10)
except ImportError:  # Python 3.10
    from backports.strenum import StrEnum


class Queue(StrEnum):
    """Celery queues: `gpu` for NeRF training and render chunks, `cpu` for the rest, `train` for CoordiNet."""

    gpu = "gpu"
    cpu = "cpu"
    train = "train"


class TaskName(StrEnum):
    """Registered Celery task names."""

    validate_scene = "lens.validate_scene"
    nerf_train = "lens.nerf_train"
    poses = "lens.poses"
    plan_render = "lens.plan_render"
    render_chunk = "lens.render_chunk"
    finalize_render = "lens.finalize_render"
    train_regressor = "lens.train_regressor"
    pipeline = "lens.pipeline"


TASK_QUEUES: dict[TaskName, Queue] = {
    TaskName.validate_scene: Queue.cpu,
    TaskName.nerf_train: Queue.gpu,
    TaskName.poses: Queue.cpu,
    TaskName.plan_render: Queue.cpu,
    TaskName.render_chunk: Queue.gpu,
    TaskName.finalize_render: Queue.cpu,
    TaskName.train_regressor: Queue.train,
    TaskName.pipeline: Queue.cpu,
}
"""The queue each task is sent to."""


class JobKind(StrEnum):
    """Kinds of job in the job store. `validate_scene` jobs are created by scene uploads, not by POST /v1/jobs."""

    validate_scene = "validate_scene"
    nerf_train = "nerf_train"
    poses = "poses"
    render = "render"
    train_regressor = "train_regressor"
    pipeline = "pipeline"


ENTRY_TASKS: dict[JobKind, TaskName] = {
    JobKind.validate_scene: TaskName.validate_scene,
    JobKind.nerf_train: TaskName.nerf_train,
    JobKind.poses: TaskName.poses,
    JobKind.render: TaskName.plan_render,
    JobKind.train_regressor: TaskName.train_regressor,
    JobKind.pipeline: TaskName.pipeline,
}
"""The task the API sends when a job of each kind is created. `plan_render` reads the poses, writes the render
chunk ledger and fans out `render_chunk` tasks; the last chunk triggers `finalize_render`."""

PIPELINE_STAGES = ("nerf_train", "poses", "render", "train_regressor")
"""Stages of a `pipeline` job, in order. Every other kind has the single stage named after it."""


class JobState(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"


TERMINAL_STATES = frozenset({JobState.succeeded, JobState.failed, JobState.cancelled})


class ValidationStatus(StrEnum):
    """Validation state of an uploaded scene."""

    pending = "pending"
    valid = "valid"
    invalid = "invalid"


MAX_PRIORITY = 9
"""Job priorities run 0 (lowest) to MAX_PRIORITY (most urgent)."""

BROKER_TRANSPORT_OPTIONS = {
    "priority_steps": list(range(MAX_PRIORITY + 1)),
    "sep": ":",
    "queue_order_strategy": "priority",
}
"""Kombu Redis transport options; the API and the workers must use the same ones."""


def celery_priority(job_priority: int) -> int:
    """Celery's Redis priority for a job priority: Redis serves 0 first, jobs say MAX_PRIORITY is most urgent."""
    return MAX_PRIORITY - job_priority


class _Payload(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ValidateScenePayload(_Payload):
    """Kwargs of `lens.validate_scene`."""

    job_id: str = Field(description="The validation job.")
    scene_id: str = Field(description="The scene to validate.")


class JobPayload(_Payload):
    """Kwargs of `lens.nerf_train`, `lens.poses`, `lens.plan_render`, `lens.finalize_render`,
    `lens.train_regressor` and `lens.pipeline`: the job reads its request from the job store."""

    job_id: str = Field(description="The job to run.")


class RenderChunkPayload(_Payload):
    """Kwargs of `lens.render_chunk`: one row of the render chunk ledger."""

    job_id: str = Field(description="The render job.")
    chunk_index: int = Field(ge=0, description="Index of the chunk in the job's ledger.")
