"""Engine, session factory and schema migration of the job store (SQLite by default, PostgreSQL when deployed)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import Connection, DateTime, Engine, create_engine, event, inspect, select, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import QueuePool

from services.db.models import Base, SchemaVersion

_PG_MIGRATION_LOCK = 0x4C454E53  # "LENS": the advisory lock that serialises migrations across API processes


@dataclass(frozen=True)
class Migration:
    """One schema step. `apply` runs inside the migration transaction."""

    version: int
    description: str
    apply: Callable[[Connection], None]


def _initial_schema(connection: Connection) -> None:
    Base.metadata.create_all(connection)


def _render_chunk_heartbeat(connection: Connection) -> None:
    """`render_chunks.heartbeat_at`, the lease of a running chunk (a version-1 database lacks it; a new one has
    it from the initial schema, which is built from the current models)."""
    if "heartbeat_at" in {column["name"] for column in inspect(connection).get_columns("render_chunks")}:
        return
    column_type = DateTime(timezone=True).compile(dialect=connection.dialect)
    connection.execute(text(f"ALTER TABLE render_chunks ADD COLUMN heartbeat_at {column_type}"))


MIGRATIONS: tuple[Migration, ...] = (
    Migration(1, "initial schema", _initial_schema),
    Migration(2, "render chunk heartbeat (lease)", _render_chunk_heartbeat),
)
"""Every schema version in order; append, never edit."""


class SchemaTooNewError(RuntimeError):
    """The database was migrated by newer code than this."""


def create_db_engine(url: str) -> Engine:
    """An engine for `url`, tuned per backend (SQLite: WAL, foreign keys, busy timeout; PostgreSQL: a pool)."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        if parsed.database and parsed.database != ":memory:":
            Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
        # One connection per process: threads queue for it in the pool instead of meeting SQLite's busy handler,
        # which sleeps up to 100 ms per retry and ruins tail latency under concurrent writes.
        engine = create_engine(
            url,
            connect_args={"check_same_thread": False, "timeout": 30},
            poolclass=QueuePool,
            pool_size=1,
            max_overflow=0,
            pool_timeout=60,
        )
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    return create_engine(url, pool_size=10, max_overflow=20, pool_pre_ping=True, pool_recycle=1800)


def _sqlite_pragmas(dbapi_connection, connection_record) -> None:
    """WAL with synchronous=NORMAL: a commit appends to the write-ahead log without an fsync (the log is synced at
    checkpoints), so a commit costs microseconds. A committed job survives a crash or kill of the API process; a
    power loss or OS crash may lose the commits made since the log was last synced, never corrupting the file.
    Deployments that need every commit on disk use PostgreSQL, which syncs each commit."""
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=30000")
    cursor.close()


def current_version(connection: Connection) -> int:
    """The schema version recorded in the database (0 for an empty one)."""
    if not inspect(connection).has_table(SchemaVersion.__tablename__):
        return 0
    versions = connection.execute(select(SchemaVersion.version)).scalars().all()
    return max(versions, default=0)


def migrate(engine: Engine, migrations: tuple[Migration, ...] = MIGRATIONS, attempts: int = 5) -> int:
    """Create or upgrade the schema to the latest version; safe when several processes start at once."""
    for attempt in range(attempts):
        try:
            return _migrate_once(engine, migrations)
        except OperationalError:
            # SQLite has no advisory lock: two processes creating the same tables race; the loser retries.
            if engine.dialect.name != "sqlite" or attempt == attempts - 1:
                raise
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


def _migrate_once(engine: Engine, migrations: tuple[Migration, ...]) -> int:
    latest = migrations[-1].version
    with engine.begin() as connection:
        if engine.dialect.name == "postgresql":
            connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": _PG_MIGRATION_LOCK})
        SchemaVersion.__table__.create(connection, checkfirst=True)
        version = current_version(connection)
        if version > latest:
            raise SchemaTooNewError(f"database schema version {version} is newer than this code's ({latest})")
        for migration in migrations:
            if migration.version > version:
                migration.apply(connection)
                connection.execute(
                    SchemaVersion.__table__.insert().values(
                        version=migration.version, description=migration.description
                    )
                )
    return latest


class Database:
    """The engine and session factory of one job store."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = create_db_engine(url)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)

    def migrate(self) -> int:
        return migrate(self.engine)

    @contextmanager
    def session(self) -> Iterator[Session]:
        """A session that commits on success and rolls back on error."""
        with self.sessions() as session:
            with session.begin():
                yield session

    def ping(self) -> None:
        """Raise when the database cannot answer `SELECT 1`."""
        with self.engine.connect() as connection:
            connection.execute(text("SELECT 1"))

    def dispose(self) -> None:
        self.engine.dispose()
