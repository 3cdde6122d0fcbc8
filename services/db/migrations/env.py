"""Alembic environment of the job store. `services.db.session` passes the connection (online mode) or the URL
(offline mode, `lens admin migrate upgrade --sql`) in `config.attributes`; nothing is read from an alembic.ini."""

from __future__ import annotations

from alembic import context

from services.db.models import Base


def run_online() -> None:
    connection = context.config.attributes["connection"]
    context.configure(
        connection=connection,
        target_metadata=Base.metadata,
        render_as_batch=connection.dialect.name == "sqlite",  # SQLite alters tables by copying them
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_offline() -> None:
    context.configure(
        url=context.config.attributes["url"], target_metadata=Base.metadata, literal_binds=True,
        dialect_opts={"paramstyle": "named"},
    )
    with context.begin_transaction():
        context.run_migrations()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
