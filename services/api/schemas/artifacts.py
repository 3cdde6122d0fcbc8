"""Artifact schemas: a job's outputs with download URLs."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field

from services.storage.keys import ArtifactKind


class ArtifactPublic(BaseModel):
    key: str = Field(description="Object key, e.g. jobs/{id}/views/000012.png.")
    name: str = Field(description="Path relative to the job's folder.")
    kind: ArtifactKind
    size: int
    modified: datetime | None = None
    url: str = Field(description="Presigned URL (S3) or this API's streaming endpoint (local store; needs the key).")
    url_expires_at: datetime | None = Field(None, description="When a presigned URL stops working.")


class ArtifactList(BaseModel):
    job_id: str
    items: list[ArtifactPublic]
    next_after: str | None = Field(None, description="Pass as `after` for the next page; null on the last page.")
