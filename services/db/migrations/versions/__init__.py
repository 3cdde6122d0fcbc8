"""Alembic revisions of the job store, oldest first by `down_revision`; append, never edit a landed one."""
