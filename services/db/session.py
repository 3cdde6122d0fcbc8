"""Engine, session factory and schema migrations of the job store (SQLite by default, PostgreSQL when deployed).

The schema is Alembic's (`services/db/migrations`). `migrate` upgrades a database to the newest revision, under
an advisory lock on PostgreSQL so that API processes starting together migrate once; `lens admin migrate` runs
the same from the command line (and as a one-shot service in compose and a Job in Kubernetes).
"""

from __future__ import annotations

import io
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.util import CommandError
from sqlalchemy import Connection, DateTime, Engine, create_engine, event, inspect, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import QueuePool

MIGRATIONS_FOLDER = Path(__file__).resolve().parent / "migrations"
LEGACY_SCHEMA_TABLE = "lens_schema"
"""The table of the hand-written schema steps that Alembic replaced (versions 1 and 2 = revision 0001)."""
LEGACY_BASELINE = "0001"
_PG_MIGRATION_LOCK = 0x4C454E53  # "LENS": the advisory lock that serialises migrations across API processes


class SchemaTooNewError(RuntimeError):
    """The database was migrated by newer code than this."""


class SchemaNotCurrentError(RuntimeError):
    """The database is behind this code's newest revision (and the process was told not to migrate it)."""


def alembic_config(connection: Connection | None = None, url: str | None = None, output=None) -> Config:
    """An Alembic config for the job store's migrations, bound to a connection (or, offline, a URL); `output`
    receives what Alembic prints (the SQL of an offline run)."""
    output = output if output is not None else io.StringIO()
    config = Config(stdout=output, output_buffer=output)
    config.set_main_option("script_location", str(MIGRATIONS_FOLDER))
    config.attributes["connection"] = connection
    config.attributes["url"] = url
    return config


def head_revision() -> str:
    """The newest revision this code knows."""
    return ScriptDirectory.from_config(alembic_config()).get_current_head()


def current_revision(connection: Connection) -> str | None:
    """The revision recorded in the database (None for an empty one; the legacy baseline for a database of the
    hand-written steps)."""
    if inspect(connection).has_table(LEGACY_SCHEMA_TABLE) and not inspect(connection).has_table("alembic_version"):
        return LEGACY_BASELINE
    return MigrationContext.configure(connection).get_current_revision()


def adopt_legacy_schema(connection: Connection) -> bool:
    """Stamp a database of the hand-written steps at the baseline revision (adding the version-2 column a
    version-1 database lacks) and drop their table. Returns whether there was one to adopt."""
    tables = set(inspect(connection).get_table_names())
    if LEGACY_SCHEMA_TABLE not in tables or "alembic_version" in tables:
        return False
    if "render_chunks" in tables:
        columns = {column["name"] for column in inspect(connection).get_columns("render_chunks")}
        if "heartbeat_at" not in columns:
            column_type = DateTime(timezone=True).compile(dialect=connection.dialect)
            connection.execute(text(f"ALTER TABLE render_chunks ADD COLUMN heartbeat_at {column_type}"))
    command.stamp(alembic_config(connection), LEGACY_BASELINE)
    connection.execute(text(f"DROP TABLE {LEGACY_SCHEMA_TABLE}"))
    return True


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


def migrate(engine: Engine, revision: str = "head", attempts: int = 5) -> str:
    """Upgrade the schema to `revision` (the newest by default); safe when several processes start at once.
    Returns the revision the database is at."""
    for attempt in range(attempts):
        try:
            return _run_locked(engine, lambda connection: _upgrade(connection, revision))
        except OperationalError:
            # SQLite has no advisory lock: two processes creating the same tables race; the loser retries.
            if engine.dialect.name != "sqlite" or attempt == attempts - 1:
                raise
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


def downgrade(engine: Engine, revision: str) -> str | None:
    """Downgrade the schema to `revision` ("base" empties the database of the farm's tables)."""
    def step(connection: Connection) -> str | None:
        _check_known(connection)
        adopt_legacy_schema(connection)
        command.downgrade(alembic_config(connection), revision)
        return MigrationContext.configure(connection).get_current_revision()

    return _run_locked(engine, step)


def check_current(engine: Engine) -> str:
    """The database's revision when it is the newest this code knows; else SchemaNotCurrentError or
    SchemaTooNewError, saying what to run."""
    with engine.connect() as connection:
        _check_known(connection)
        current, head = current_revision(connection), head_revision()
    if current != head:
        raise SchemaNotCurrentError(
            f"job store schema is at revision {current or 'none (empty)'}, this code needs {head}: "
            "run `lens admin migrate`"
        )
    return current


def _run_locked(engine: Engine, step):
    with engine.begin() as connection:
        if engine.dialect.name == "postgresql":
            connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": _PG_MIGRATION_LOCK})
        return step(connection)


def _check_known(connection: Connection) -> None:
    current = current_revision(connection)
    if current is None:
        return
    try:
        known = ScriptDirectory.from_config(alembic_config()).get_revision(current) is not None
    except CommandError:
        known = False
    if not known:
        raise SchemaTooNewError(
            f"database schema revision {current} is not one this code knows (newest: {head_revision()}); "
            "it was migrated by newer code"
        )


def _upgrade(connection: Connection, revision: str) -> str:
    _check_known(connection)
    adopt_legacy_schema(connection)
    command.upgrade(alembic_config(connection), revision)
    return MigrationContext.configure(connection).get_current_revision()


class Database:
    """The engine and session factory of one job store."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = create_db_engine(url)
        self.sessions = sessionmaker(self.engine, expire_on_commit=False)

    def migrate(self) -> str:
        """Upgrade the schema to the newest revision; returns it."""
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
