"""The job store schema: created on first start, migrated idempotently, refused when newer than the code."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import pytest
from farm_servers import ScratchPostgres
from sqlalchemy import inspect, select, text

from services.db import MIGRATIONS, Database, Job, JobStage, RenderChunk, SchemaTooNewError, utcnow
from services.db.session import Migration, migrate

TABLES = {"lens_schema", "api_keys", "scenes", "jobs", "job_stages", "render_chunks"}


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
    assert db.migrate() == MIGRATIONS[-1].version
    assert TABLES <= set(inspect(db.engine).get_table_names())
    # Several processes starting at once: each migration runs once.
    with ThreadPoolExecutor(4) as pool:
        assert list(pool.map(lambda _: Database(database_url).migrate(), range(4))) == [MIGRATIONS[-1].version] * 4
    with db.engine.connect() as connection:
        versions = connection.execute(text("SELECT version FROM lens_schema ORDER BY version")).scalars().all()
    assert versions == [migration.version for migration in MIGRATIONS]
    db.dispose()


def test_a_later_migration_is_applied_once(database_url):
    db = Database(database_url)
    db.migrate()

    def add_column(connection) -> None:
        connection.execute(text("ALTER TABLE jobs ADD COLUMN note VARCHAR(20)"))

    newer = MIGRATIONS[-1].version + 1
    later = (*MIGRATIONS, Migration(newer, "jobs.note", add_column))
    assert migrate(db.engine, later) == newer
    assert migrate(db.engine, later) == newer
    assert "note" in {column["name"] for column in inspect(db.engine).get_columns("jobs")}
    # Code that knows only the older versions refuses the newer database instead of corrupting it.
    with pytest.raises(SchemaTooNewError, match=f"version {newer}"):
        migrate(db.engine)
    db.dispose()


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
