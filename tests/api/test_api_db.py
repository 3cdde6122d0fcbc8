"""The job store schema (Alembic): created on first start, upgraded and downgraded on SQLite and PostgreSQL, equal
to the models, adopted from the earlier hand-written steps, refused when newer than the code."""

from __future__ import annotations

import subprocess
import sys

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from farm_servers import ScratchPostgres
from sqlalchemy import create_engine, inspect, select, text

from services.db import Base, Database, Job, JobStage, RenderChunk, SchemaTooNewError, downgrade, head_revision, utcnow
from services.db.session import SchemaNotCurrentError, check_current, migrate

TABLES = {"alembic_version", "api_keys", "scenes", "jobs", "job_stages", "render_chunks", "dispatch_outbox"}
HEAD = "0005_issue20"
"""The newest revision, written out: a migration added without moving this (or a second head) fails here."""


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path):
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'store.db'}"
        return
    database = ScratchPostgres()
    yield database.url
    database.drop()


def test_schema_is_created_then_left_alone(database_url):
    db = Database(database_url)
    assert db.migrate() == head_revision() == HEAD
    assert TABLES <= set(inspect(db.engine).get_table_names())
    # Several API processes starting at once (Alembic's context is per process): each ends at the head.
    starts = [
        subprocess.Popen(
            [sys.executable, "-c", f"from services.db import Database; print(Database({database_url!r}).migrate())"],
            stdout=subprocess.PIPE,
            text=True,
        )
        for _ in range(4)
    ]
    assert [start.communicate(timeout=120)[0].strip() for start in starts] == [HEAD] * 4
    with db.engine.connect() as connection:
        assert connection.execute(text("SELECT version_num FROM alembic_version")).scalars().all() == [HEAD]
    db.dispose()


def test_upgrade_to_head_and_back_to_base(database_url):
    db = Database(database_url)
    assert db.migrate() == HEAD
    assert downgrade(db.engine, "base") is None
    # Back at base only Alembic's bookkeeping table is left; then up again to a working store.
    assert set(inspect(db.engine).get_table_names()) == {"alembic_version"}
    assert db.migrate() == HEAD
    with db.session() as session:
        session.add(Job(kind="render", request={}, request_hash="h"))
    db.dispose()


def test_the_migrations_build_exactly_the_models(database_url):
    # Alembic's autogenerate compares the migrated database with the models: no table, column, type, index
    # or constraint may differ, so a model change without a revision fails here.
    db = Database(database_url)
    db.migrate()
    with db.engine.connect() as connection:
        context = MigrationContext.configure(connection, opts={"compare_type": True})
        assert compare_metadata(context, Base.metadata) == []
    db.dispose()


def test_a_newer_database_is_refused_and_a_behind_one_named(database_url):
    db = Database(database_url)
    assert check_current_raises(db, SchemaNotCurrentError, "run `lens admin migrate`")
    db.migrate()
    assert check_current(db.engine) == HEAD
    with db.engine.begin() as connection:  # as if newer code had migrated it
        connection.execute(text("UPDATE alembic_version SET version_num = '0999'"))
    with pytest.raises(SchemaTooNewError, match="revision 0999 is not one this code knows"):
        db.migrate()
    assert check_current_raises(db, SchemaTooNewError, "0999")
    db.dispose()


def check_current_raises(db: Database, error: type[Exception], text_in_message: str) -> bool:
    with pytest.raises(error, match=text_in_message.replace("`", ".")):
        check_current(db.engine)
    return True


def test_a_database_of_the_hand_written_steps_is_adopted(database_url):
    engine = create_engine(database_url)
    migrate(engine, "0001")  # version 2 of the earlier steps had exactly revision 0001's tables, plus their own
    with engine.begin() as connection:
        connection.execute(text("DROP TABLE alembic_version"))
        connection.execute(text("CREATE TABLE lens_schema (version INTEGER PRIMARY KEY, description VARCHAR(200))"))
        connection.execute(text("INSERT INTO lens_schema VALUES (1, 'initial schema'), (2, 'chunk heartbeat')"))
        connection.execute(
            text(
                "INSERT INTO api_keys (id, name, prefix, key_hash, created_at) "
                "VALUES ('k1', 'ops', 'lens_ab', 'h', CURRENT_TIMESTAMP)"
            )
        )
    assert migrate(engine) == HEAD
    tables = set(inspect(engine).get_table_names())
    assert "lens_schema" not in tables and TABLES <= tables
    with engine.connect() as connection:  # the data survived the adoption
        assert connection.execute(text("SELECT name FROM api_keys")).scalars().all() == ["ops"]
    engine.dispose()


def test_the_tenancy_revision_backfills_owners(database_url):
    # A job store at 0001: two keys, a scene and a job of each, and a scene and a job without a key.
    engine = create_engine(database_url)
    migrate(engine, "0001")
    scene = ("INSERT INTO scenes (id, name, format, root, archive_key, archive_kind, archive_bytes, archive_members, "
             "api_key_id, validation_status, created_at) VALUES (:id, 'n', 'f', '', 'k', 'zip', 10, 1, :key, 'valid', "
             "CURRENT_TIMESTAMP)")
    job = ("INSERT INTO jobs (id, kind, state, priority, depends_on, request, request_hash, api_key_id, progress_done, "
           "progress_total, attempts, created_at, updated_at) VALUES (:id, 'render', 'queued', 5, '[]', '{}', 'h', "
           ":key, 0, 0, 0, CURRENT_TIMESTAMP, CURRENT_TIMESTAMP)")
    with engine.begin() as connection:
        for key in ("alice", "bob"):
            connection.execute(text("INSERT INTO api_keys (id, name, prefix, key_hash, created_at) VALUES "
                                    "(:id, :name, 'lens_x', :hash, CURRENT_TIMESTAMP)"),
                               {"id": f"k-{key}", "name": key, "hash": f"h-{key}"})
        for ident, key in (("a", "k-alice"), ("b", "k-bob"), ("none", None)):
            connection.execute(text(scene), {"id": f"s-{ident}", "key": key})
            connection.execute(text(job), {"id": f"j-{ident}", "key": key})
    assert migrate(engine) == HEAD
    with engine.connect() as connection:
        keys = connection.execute(text("SELECT name, owner, role FROM api_keys ORDER BY name")).all()
        scenes = connection.execute(text("SELECT id, owner FROM scenes ORDER BY id")).all()
        jobs = connection.execute(text("SELECT id, owner, artifact_bytes FROM jobs ORDER BY id")).all()
    engine.dispose()
    # Each key becomes its own owner (named like the key) with the `user` role; records take their key's owner,
    # and the ones without a key the empty owner that only admin keys see; no artifact bytes are known yet.
    assert [tuple(row) for row in keys] == [("alice", "alice", "user"), ("bob", "bob", "user")]
    assert [tuple(row) for row in scenes] == [("s-a", "alice"), ("s-b", "bob"), ("s-none", "")]
    assert [tuple(row) for row in jobs] == [("j-a", "alice", 0), ("j-b", "bob", 0), ("j-none", "", 0)]


def test_lens_admin_migrate_command(tmp_path):
    env = {"LENS_DATA_DIR": str(tmp_path), "PATH": "/usr/bin:/bin"}
    lens = [sys.executable, "-m", "services.cli", "admin", "migrate"]

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*lens, *args], env=env, capture_output=True, text=True, timeout=120)

    behind = run("current")
    assert behind.returncode == 1 and "database: none (empty)" in behind.stdout and f"code:     {HEAD}" in behind.stdout
    assert run().stdout.strip() == f"job store schema at revision {HEAD}"
    assert run("current").returncode == 0
    down = run("downgrade", "base")
    assert down.returncode == 0 and "base (empty)" in down.stdout
    unknown = run("upgrade", "0042")
    assert unknown.returncode == 1 and "Error: revision: Can't locate revision identified by '0042'" in unknown.stderr
    assert "Traceback" not in unknown.stderr
    sql = run("upgrade", "--sql")
    assert sql.returncode == 0 and "CREATE TABLE render_chunks" in sql.stdout
    assert "0001  Initial schema" in run("history").stdout


def test_render_ledger_rows_and_cascade(database_url):
    db = Database(database_url)
    db.migrate()
    with db.session() as session:
        job = Job(kind="render", request={}, request_hash="h", stages=[JobStage(position=0, name="render")])
        session.add(job)
        session.flush()
        # 10 poses in chunks of 4: [0, 4), [4, 8), [8, 10).
        for index, first in enumerate(range(0, 10, 4)):
            session.add(RenderChunk(job_id=job.id, index=index, first_pose=first, pose_count=min(4, 10 - first)))
        job_id = job.id
    with db.session() as session:
        chunks = session.scalars(select(RenderChunk).where(RenderChunk.job_id == job_id).order_by("index")).all()
        assert [(c.first_pose, c.pose_count, c.state) for c in chunks] == [
            (0, 4, "queued"),
            (4, 4, "queued"),
            (8, 2, "queued"),
        ]
        loaded = session.get(Job, job_id)
        assert loaded.created_at.tzinfo is not None and loaded.created_at <= utcnow()
        session.delete(loaded)
    with db.session() as session:
        assert session.scalars(select(RenderChunk).where(RenderChunk.job_id == job_id)).all() == []
        assert session.scalars(select(JobStage).where(JobStage.job_id == job_id)).all() == []
    db.dispose()


def test_an_api_told_not_to_migrate_refuses_a_schema_that_is_behind(tmp_path):
    env = {"LENS_DATA_DIR": str(tmp_path), "LENS_MIGRATE_ON_START": "false", "PATH": "/usr/bin:/bin"}
    uvicorn = [sys.executable, "-m", "uvicorn", "--factory", "services.api.main:create_app", "--port", "0"]
    started = subprocess.run(uvicorn, env=env, capture_output=True, text=True, timeout=120)
    # uvicorn reports the failed lifespan and exits 3; the reason names the revisions and the command to run.
    assert started.returncode != 0
    reason = f"job store schema is at revision none (empty), this code needs {HEAD}: run `lens admin migrate`"
    assert reason in started.stderr
