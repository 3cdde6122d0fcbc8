"""Stage leases: `job_stages.worker` and `job_stages.heartbeat_at`.

Every stage, not only a render chunk, holds a lease while it runs: its worker is recorded when it starts and its
heartbeat renewed while the task lives (workers.leases.StageLeaseKeeper); the reconciler re-sends a running stage
whose heartbeat is older than `LENS_STAGE_LEASE_S` (workers.reconciler). Both columns are NULL for stages that
never started, and for stages started before this revision (which the reconciler leaves alone).

Revision ID: 0004_issue18l
Revises: 0003_issue18t
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004_issue18l"
down_revision = "0003_issue18t"
branch_labels = None
depends_on = None


def upgrade() -> None:
    # A store adopted from the hand-written steps may have been created from newer models: add what is missing.
    offline = op.get_context().as_sql  # `lens admin migrate upgrade --sql`: no database to look at
    present = set() if offline else {column["name"] for column in sa.inspect(op.get_bind()).get_columns("job_stages")}
    if "worker" not in present:
        op.add_column("job_stages", sa.Column("worker", sa.String(255), nullable=True))
    if "heartbeat_at" not in present:
        op.add_column("job_stages", sa.Column("heartbeat_at", sa.DateTime(timezone=True), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("job_stages") as table:
        table.drop_column("heartbeat_at")
        table.drop_column("worker")
