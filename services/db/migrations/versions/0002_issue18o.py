"""The dispatch outbox (issue #18): a job's entry task, written in the transaction that creates the job and sent
after the commit, by the API or (when the broker was down) by the reconciler.

Revision ID: 0002_issue18o
Revises: 0001
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002_issue18o"
down_revision = "0001"
branch_labels = None
depends_on = None


def utc() -> sa.DateTime:
    return sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "dispatch_outbox",
        sa.Column("id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("job_id", sa.String(36), sa.ForeignKey("jobs.id", ondelete="CASCADE"), nullable=False),
        sa.Column("task", sa.String(64), nullable=False),
        sa.Column("task_id", sa.String(255), nullable=False),
        sa.Column("payload", sa.JSON(), nullable=False),
        sa.Column("priority", sa.Integer(), nullable=False),
        sa.Column("attempts", sa.Integer(), nullable=False),
        sa.Column("last_error", sa.Text(), nullable=True),
        sa.Column("created_at", utc(), nullable=False),
        sa.Column("next_attempt_at", utc(), nullable=False),
        sa.Column("sent_at", utc(), nullable=True),
    )
    op.create_index("ix_dispatch_outbox_unsent", "dispatch_outbox", ["sent_at", "next_attempt_at"])
    op.create_index("ix_dispatch_outbox_job", "dispatch_outbox", ["job_id"])


def downgrade() -> None:
    op.drop_index("ix_dispatch_outbox_job", table_name="dispatch_outbox")
    op.drop_index("ix_dispatch_outbox_unsent", table_name="dispatch_outbox")
    op.drop_table("dispatch_outbox")
