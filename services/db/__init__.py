"""The job store: SQLAlchemy models and the database handle (schema created or migrated on start)."""

from __future__ import annotations

from services.db.models import ApiKey, Base, Job, JobStage, RenderChunk, Scene, new_id, utcnow
from services.db.session import MIGRATIONS, Database, SchemaTooNewError, migrate

__all__ = [
    "MIGRATIONS",
    "ApiKey",
    "Base",
    "Database",
    "Job",
    "JobStage",
    "RenderChunk",
    "Scene",
    "SchemaTooNewError",
    "migrate",
    "new_id",
    "utcnow",
]
