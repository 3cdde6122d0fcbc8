"""Job schemas: the request body of POST /v1/jobs (a union on `kind`) and the job records.

The request bodies are the farm domain's job requests (`services.domain.specs`: per-stage specs composed into
one request per kind); this module adds what the API answers.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, Field

from services.api.schemas.common import Page
from services.domain.specs import (
    JobRef,
    JobRequest,
    NerfTrainJob,
    PipelineJob,
    PosesJob,
    RenderJob,
    TrainRegressorJob,
)
from services.domain.vocabulary import ErrorReason, JobKind, JobState, Stage

__all__ = [
    "JobCreate",
    "JobError",
    "JobLinks",
    "JobList",
    "JobPublic",
    "JobRef",
    "JobSummary",
    "NerfTrainJobCreate",
    "PipelineJobCreate",
    "PosesJobCreate",
    "Progress",
    "RenderJobCreate",
    "StagePublic",
    "Timings",
    "TrainRegressorJobCreate",
]

JobCreate = JobRequest
"""The body of POST /v1/jobs."""
NerfTrainJobCreate = NerfTrainJob
PosesJobCreate = PosesJob
RenderJobCreate = RenderJob
TrainRegressorJobCreate = TrainRegressorJob
PipelineJobCreate = PipelineJob


class Progress(BaseModel):
    done: int
    total: int
    fraction: float | None = Field(None, description="done / total, when total is known.")


class JobError(BaseModel):
    reason: ErrorReason = Field(description="Stable machine name, e.g. scene_invalid, dispatch_failed, chunk_failed.")
    message: str


class Timings(BaseModel):
    created_at: datetime
    dispatched_at: datetime | None = None
    started_at: datetime | None = None
    finished_at: datetime | None = None
    queued_s: float | None = Field(None, description="Seconds from creation to start (or to now).")
    running_s: float | None = Field(None, description="Seconds from start to finish (or to now).")


class StagePublic(BaseModel):
    name: Stage
    state: JobState
    progress: Progress
    started_at: datetime | None = None
    finished_at: datetime | None = None
    error: str | None = None


class JobLinks(BaseModel):
    self: str
    artifacts: str
    cancel: str


class JobSummary(BaseModel):
    id: str
    kind: JobKind
    state: JobState
    priority: int
    scene_id: str | None
    stage: Stage | None = Field(None, description="The stage running now (or the last one).")
    progress: Progress
    error: JobError | None = None
    attempts: int
    timings: Timings
    links: JobLinks


class JobPublic(JobSummary):
    stages: list[StagePublic]
    depends_on: list[str]
    request: dict[str, Any] = Field(description="The validated request body.")


class JobList(Page):
    items: list[JobSummary]
