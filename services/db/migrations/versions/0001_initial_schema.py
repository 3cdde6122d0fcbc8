"""Initial schema: API keys, scenes, jobs, job stages and the render chunk ledger.

The job store as it stood when migrations moved to Alembic, with the chunk lease (`render_chunks.heartbeat_at`).
A database made by the earlier hand-written steps (table `lens_schema`) is stamped at this revision instead
(services.db.session.adopt_legacy_schema).

Revision ID: 0001
Revises:
Create Date: 2026-12-17
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def utc() -> sa.DateTime:
    return sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "api_keys",
        sa.Column("id", sa.String(36), primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("prefix", sa.String(16), nullable=False),
        sa.Column("key_hash", sa.String(64), nullable=False, unique=True),
        sa.Column("created_at", utc(), nullable=False),
        sa.Column("revoked_at", utc(), nullable=True),
    )
    op.create_table(
        "scenes",
        sa.Column("id", sa.String(36), primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("format", sa.String(32), nullable=False),
        sa.Column("root", sa.String(1024), nullable=False),
        sa.Column("archive_key", sa.String(1024), nullable=False),
        sa.Column("archive_kind", sa.String(8), nullable=False),
        sa.Column("archive_bytes", sa.BigInteger(), nullable=False),
        sa.Column("archive_members", sa.Integer(), nullable=False),
        sa.Column("source_uri", sa.String(2048), nullable=True),
        sa.Column("api_key_id", sa.String(36), sa.ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True),
        sa.Column("validation_status", sa.String(16), nullable=False),
        sa.Column("validation_error", sa.Text(), nullable=True),
        sa.Column("validation_job_id", sa.String(36), nullable=True),
        sa.Column("frames", sa.Integer(), nullable=True),
        sa.Column("split_sizes", sa.JSON(), nullable=True),
        sa.Column("bounds", sa.JSON(), nullable=True),
        sa.Column("metric_scale", sa.Double(), nullable=True),
        sa.Column("validated_at", utc(), nullable=True),
        sa.Column("created_at", utc(), nullable=False),
    )
    op.create_index("ix_scenes_created", "scenes", ["created_at"])
    op.create_table(
        "jobs",
        sa.Column("id", sa.String(36), primary_key=True),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("priority", sa.Integer(), nullable=False),
        sa.Column("scene_id", sa.String(36), sa.ForeignKey("scenes.id", ondelete="SET NULL"), nullable=True),
        sa.Column("depends_on", sa.JSON(), nullable=False),
        sa.Column("request", sa.JSON(), nullable=False),
        sa.Column("request_hash", sa.String(64), nullable=False),
        sa.Column("idempotency_key", sa.String(255), nullable=True),
        sa.Column("api_key_id", sa.String(36), sa.ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True),
        sa.Column("stage", sa.String(64), nullable=True),
        sa.Column("progress_done", sa.BigInteger(), nullable=False),
        sa.Column("progress_total", sa.BigInteger(), nullable=False),
        sa.Column("error_reason", sa.String(64), nullable=True),
        sa.Column("error_message", sa.Text(), nullable=True),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("created_at", utc(), nullable=False),
        sa.Column("dispatched_at", utc(), nullable=True),
        sa.Column("started_at", utc(), nullable=True),
        sa.Column("finished_at", utc(), nullable=True),
        sa.Column("updated_at", utc(), nullable=False),
        sa.UniqueConstraint("api_key_id", "idempotency_key", name="uq_jobs_idempotency"),
    )
    op.create_index("ix_jobs_state_kind", "jobs", ["state", "kind"])
    op.create_index("ix_jobs_scene", "jobs", ["scene_id"])
    op.create_index("ix_jobs_created", "jobs", ["created_at"])
    op.create_table(
        "job_stages",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("job_id", sa.String(36), sa.ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
        sa.Column("position", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("progress_done", sa.BigInteger(), nullable=False),
        sa.Column("progress_total", sa.BigInteger(), nullable=False),
        sa.Column("started_at", utc(), nullable=True),
        sa.Column("finished_at", utc(), nullable=True),
        sa.Column("error_message", sa.Text(), nullable=True),
        sa.UniqueConstraint("job_id", "position", name="uq_job_stages_position"),
    )
    op.create_table(
        "render_chunks",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("job_id", sa.String(36), sa.ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("first_pose", sa.Integer(), nullable=False),
        sa.Column("pose_count", sa.Integer(), nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("worker", sa.String(255), nullable=True),
        sa.Column("started_at", utc(), nullable=True),
        sa.Column("finished_at", utc(), nullable=True),
        sa.Column("error_message", sa.Text(), nullable=True),
        sa.Column("heartbeat_at", utc(), nullable=True),
        sa.UniqueConstraint("job_id", "index", name="uq_render_chunks_index"),
    )


def downgrade() -> None:
    op.drop_table("render_chunks")
    op.drop_table("job_stages")
    op.drop_index("ix_jobs_created", table_name="jobs")
    op.drop_index("ix_jobs_scene", table_name="jobs")
    op.drop_index("ix_jobs_state_kind", table_name="jobs")
    op.drop_table("jobs")
    op.drop_index("ix_scenes_created", table_name="scenes")
    op.drop_table("scenes")
    op.drop_table("api_keys")
