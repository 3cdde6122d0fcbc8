"""Streaming datasets: `render_chunks.dataset_version`.

A streaming pipeline's trainer starts while the farm renders and takes each render chunk once it is finalised. The
chunk's finaliser gives it the next dataset version of its job (one conditional UPDATE, once per chunk whoever
rendered it) and writes the cumulative chunk list of that version (`jobs/{id}/dataset/versions/`). NULL for a chunk
not finalised yet and for every chunk of a job that does not stream.

Revision ID: 0005_issue20
Revises: 0004_issue18l
Create Date: 2026-12-18
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0005_issue20"
down_revision = "0004_issue18l"
branch_labels = None
depends_on = None


def upgrade() -> None:
    offline = op.get_context().as_sql  # `lens admin migrate upgrade --sql`: no database to look at
    columns = [] if offline else sa.inspect(op.get_bind()).get_columns("render_chunks")
    present = {column["name"] for column in columns}
    if "dataset_version" not in present:
        op.add_column("render_chunks", sa.Column("dataset_version", sa.Integer(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("render_chunks") as table:
        table.drop_column("dataset_version")
