"""What crosses the broker: the payloads (ids only), priorities and transport options. Torch-free.

The task names, queues and stage graph are `services.domain.stages`; the API sends these tasks by name
(`services.dispatch`), the workers register functions under the same names and validate their keyword arguments
with the payload models here.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from services.domain.stages import ENTRY_TASKS, PIPELINE_STAGES, STAGE_TASKS, TASK_QUEUES, Queue, TaskName
from services.domain.vocabulary import TERMINAL_STATES, JobKind, JobState, ValidationStatus

__all__ = [
    "BROKER_TRANSPORT_OPTIONS",
    "ENTRY_TASKS",
    "MAX_PRIORITY",
    "PIPELINE_STAGES",
    "STAGE_TASKS",
    "TASK_QUEUES",
    "TERMINAL_STATES",
    "JobKind",
    "JobPayload",
    "JobState",
    "Queue",
    "RenderChunkPayload",
    "TaskName",
    "ValidateScenePayload",
    "ValidationStatus",
    "celery_priority",
]
"""The vocabulary and the task registry live in `services.domain`; they are named here too because they are
what crosses the broker."""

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
