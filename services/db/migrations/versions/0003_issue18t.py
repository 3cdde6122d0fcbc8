"""Tenancy: every API key belongs to an owner with a role; scenes and jobs record their owner; jobs record the
bytes of their artifacts (the stored-bytes quota).

Backfill: an existing key's owner is its name (before owners, each key stood for whoever it was named after) and
its role `user`; an existing scene or job takes its key's owner, and one without a key (its key deleted, or made
by hand) gets the empty owner, which no key has, so only admin keys see it. Artifact bytes start at 0 (unknown
for jobs that ended before this revision; counted from the next stage a job ends).

Revision ID: 0003_issue18t
Revises: 0002_issue18o
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003_issue18t"
down_revision = "0002_issue18o"
branch_labels = None
depends_on = None

OWNER = sa.String(200)


def upgrade() -> None:
    # Plain ADD COLUMN with a server default (no table copy on SQLite, and `lens admin migrate upgrade --sql` can
    # print it); the defaults stay, as in the models.
    op.add_column("api_keys", sa.Column("owner", OWNER, nullable=False, server_default=""))
    op.add_column("api_keys", sa.Column("role", sa.String(16), nullable=False, server_default="user"))
    op.execute("UPDATE api_keys SET owner = name")
    for table in ("scenes", "jobs"):
        op.add_column(table, sa.Column("owner", OWNER, nullable=False, server_default=""))
        op.execute(f"UPDATE {table} SET owner = COALESCE((SELECT api_keys.owner FROM api_keys "
                   f"WHERE api_keys.id = {table}.api_key_id), '')")
    op.add_column("jobs", sa.Column("artifact_bytes", sa.BigInteger(), nullable=False, server_default="0"))
    op.create_index("ix_scenes_owner", "scenes", ["owner", "created_at"])
    op.create_index("ix_jobs_owner_state", "jobs", ["owner", "state"])


def downgrade() -> None:
    op.drop_index("ix_jobs_owner_state", table_name="jobs")
    op.drop_index("ix_scenes_owner", table_name="scenes")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("artifact_bytes")
        batch.drop_column("owner")
    with op.batch_alter_table("scenes") as batch:
        batch.drop_column("owner")
    with op.batch_alter_table("api_keys") as batch:
        batch.drop_column("role")
        batch.drop_column("owner")
