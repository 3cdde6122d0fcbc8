"""The job store: SQLAlchemy models and the database handle (schema migrated by Alembic at start-up or by
`lens admin migrate`)."""

from __future__ import annotations

from services.db.models import ApiKey, Base, DispatchRecord, Job, JobStage, RenderChunk, Scene, new_id, utcnow
from services.db.session import Database, SchemaNotCurrentError, SchemaTooNewError, downgrade, head_revision, migrate

__all__ = [
    "ApiKey",
    "Base",
    "Database",
    "DispatchRecord",
    "Job",
    "JobStage",
    "RenderChunk",
    "Scene",
    "SchemaNotCurrentError",
    "SchemaTooNewError",
    "downgrade",
    "head_revision",
    "migrate",
    "new_id",
    "utcnow",
]
