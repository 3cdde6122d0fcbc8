"""The reconciler pass by pass, in this process, against a real Redis (its own port) and a SQLite job store:
what it sends again, what it leaves alone, and that several reconcilers send a lost message once. Time is moved
by passing `now`, so nothing sleeps."""

from __future__ import annotations

import json
import os
import threading
import time
from datetime import timedelta

import pytest
from faultfarm import RedisProcess
from sqlalchemy import create_engine, inspect, select, text, update

from services.contracts import JobKind, JobPayload, JobState, TaskName
from services.db import Database, Job, JobStage, RenderChunk, utcnow
from services.db.session import head_revision, migrate
from services.dispatch import Dispatcher
from workers import jobstate
from workers.reconciler import Reconciler, broker_task_ids, queue_keys
from workers.settings import WorkerSettings
from workers.tasks.render import chunk_task_id

LEASE_S, GRACE_S, CAP = 10.0, 5.0, 3


@pytest.fixture(scope="module")
def redis_server(tmp_path_factory):
    server = RedisProcess(tmp_path_factory.mktemp("reconciler-redis"))
    yield server
    server.stop()


@pytest.fixture
def settings(tmp_path, redis_server) -> WorkerSettings:
    with redis_server.client() as client:
        client.flushall()
    return WorkerSettings(data_dir=tmp_path, database_url=f"sqlite:///{tmp_path / 'lens.db'}",
                          broker_url=redis_server.url, chunk_lease_s=LEASE_S, reconcile_grace_s=GRACE_S,
                          chunk_max_attempts=CAP)


@pytest.fixture
def db(settings):
    database = Database(settings.resolved_database_url)
    database.migrate()
    yield database
    database.dispose()


@pytest.fixture
def reconciler(settings, db):
    reconciler = Reconciler(settings)
    yield reconciler
    reconciler.close()


def messages(redis_server) -> list[tuple[str, str, dict]]:
    """(task name, task id, kwargs) of every message waiting in Redis, from the raw lists."""
    found = []
    with redis_server.client() as client:
        for queue in ("gpu", "cpu", "train"):
            for key in queue_keys(queue):
                for raw in client.lrange(key, 0, -1):
                    message = json.loads(raw)
                    headers = message["headers"]
                    found.append((headers["task"], headers["id"], json.loads(_body(message))[1]))
    return sorted(found, key=lambda item: item[1])


def _body(message: dict) -> bytes:
    import base64

    return base64.b64decode(message["body"])


def add_job(db, kind: JobKind, stages: tuple[str, ...], **fields) -> str:
    with db.session() as session:
        job = Job(kind=kind.value, request={}, request_hash="",
                  stages=[JobStage(position=i, name=name) for i, name in enumerate(stages)], **fields)
        session.add(job)
        session.flush()
        return job.id


def running_render(db, chunks: int, planned_at) -> str:
    """A running render job with `chunks` queued chunks of 2 poses, planned at `planned_at`."""
    job_id = add_job(db, JobKind.render, ("render",), state=JobState.running.value, stage="render")
    with db.session() as session:
        session.execute(update(JobStage).where(JobStage.job_id == job_id).values(state=JobState.running.value))
        jobstate.ensure_chunks(session, job_id, chunks * 2, 2, planned_at)
    return job_id


def test_broker_task_ids_sees_every_priority_and_unacked_messages(settings, redis_server):
    dispatcher = Dispatcher(settings.broker_url)
    try:
        for priority in (0, 5, 9):  # Redis sub-queues gpu, gpu:4, gpu:9
            dispatcher.send(TaskName.finalize_render, JobPayload(job_id=f"p{priority}"), f"task-{priority}", priority)
        with dispatcher.celery.connection_for_read() as connection, redis_server.client() as client:
            taken = connection.default_channel.basic_get("cpu", no_ack=False)  # a consumer holds one, unacked
            assert client.hlen("unacked") == 1 and taken.headers["id"] in {"task-0", "task-5", "task-9"}
            # Two still wait in their priority lists; the delivered one is found in the unacked hash.
            waiting = {task_id for _, task_id, _ in messages(redis_server)}
            assert len(waiting) == 2 and taken.headers["id"] not in waiting
            assert broker_task_ids(client) == {"task-0", "task-5", "task-9"}
            # Kombu indexed the delivery at its time t0 (just now). Asked 60 s later with a 30 s limit, the
            # delivery is 60 s old > 30 s, so it counts as lost (a SIGKILLed worker's message waits unacked for
            # the visibility timeout); asked now, 0 s old <= 30 s, it is still present.
            later = time.time() + 60
            assert broker_task_ids(client, unacked_max_age_s=30, now=later) == waiting
            assert broker_task_ids(client, unacked_max_age_s=30) == {"task-0", "task-5", "task-9"}
    finally:
        dispatcher.close()


def test_lost_queued_chunks_are_sent_once(settings, db, reconciler, redis_server):
    planned = utcnow() - timedelta(seconds=60)
    job_id = running_render(db, 3, planned)
    dispatcher = Dispatcher(settings.broker_url)
    dispatcher.send(TaskName.render_chunk, _chunk_payload(job_id, 1), chunk_task_id(job_id, 1))  # chunk 1 is there
    dispatcher.close()
    report = reconciler.run_once()
    # Chunks 0 and 2 had no message and were last sent 60 s ago (grace 5 s): sent again, chunk 1 left alone.
    assert report.resent_chunks == [chunk_task_id(job_id, 0), chunk_task_id(job_id, 2)]
    assert [(name, task_id) for name, task_id, _ in messages(redis_server)] == [
        ("lens.render_chunk", chunk_task_id(job_id, i)) for i in range(3)]
    assert reconciler.run_once().resent_chunks == []  # now every chunk has its message
    with redis_server.client() as client:
        client.flushall()  # the broker forgets everything again
    # Chunk 1 was last sent 60 s ago: at once. Chunks 0 and 2 were sent just now: only once the grace has passed.
    assert reconciler.run_once().resent_chunks == [chunk_task_id(job_id, 1)]
    later = reconciler.run_once(now=utcnow() + timedelta(seconds=GRACE_S + 1))
    assert later.resent_chunks == [chunk_task_id(job_id, 0), chunk_task_id(job_id, 2)]
    assert len(messages(redis_server)) == 3


def _chunk_payload(job_id: str, index: int):
    from services.contracts import RenderChunkPayload

    return RenderChunkPayload(job_id=job_id, chunk_index=index)


def test_concurrent_reconcilers_send_a_lost_chunk_once(settings, db, redis_server):
    job_id = running_render(db, 4, utcnow() - timedelta(seconds=60))
    reconcilers = [Reconciler(settings) for _ in range(4)]
    barrier = threading.Barrier(len(reconcilers))
    reports = []

    def run(reconciler: Reconciler) -> None:
        barrier.wait()
        reports.append(reconciler.run_once())

    threads = [threading.Thread(target=run, args=(reconciler,)) for reconciler in reconcilers]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    for reconciler in reconcilers:
        reconciler.close()
    # Four passes at once over 4 lost chunks: each chunk is claimed by exactly one of them.
    sent = sorted(task_id for report in reports for task_id in report.resent_chunks)
    assert len(reports) == 4 and len(sent) == 4 and len(set(sent)) == 4
    assert len(messages(redis_server)) == 4 and {kwargs["job_id"] for *_, kwargs in messages(redis_server)} == {
        job_id}


def test_expired_leases_hand_chunks_on_or_fail_the_job_at_the_cap(settings, db, reconciler, redis_server):
    now = utcnow()
    rendering, capped = running_render(db, 2, now), running_render(db, 1, now)
    with db.session() as session:
        assert jobstate.claim_chunk(session, rendering, 0, "gpu0@host/10", now, LEASE_S)
        assert jobstate.claim_chunk(session, rendering, 1, "gpu1@host/11", now, LEASE_S)
        assert jobstate.claim_chunk(session, capped, 0, "gpu2@host/12", now, LEASE_S)
        # `capped` has been started CAP times already.
        session.execute(update(RenderChunk).where(RenderChunk.job_id == capped).values(attempts=CAP))
    later = now + timedelta(seconds=LEASE_S + 1)
    with db.session() as session:  # gpu1 is alive: it renewed its lease just now
        assert jobstate.touch_chunk(session, rendering, 1, "gpu1@host/11", later)
    report = reconciler.run_once(now=later)
    assert report.lost_chunks == [f"{rendering}-chunk-000000"] and report.failed_chunks == [f"{capped}-chunk-000000"]
    with db.session() as session:
        rows = {row.index: row for row in session.scalars(select(RenderChunk).where(RenderChunk.job_id == rendering))}
        # 11 s since gpu0's claim, with a 10 s lease.
        assert (rows[0].state, rows[0].attempts) == ("queued", 1)
        assert rows[0].error_message == "worker gpu0@host/10 lost: no heartbeat for 11.0 s (lease 10 s)"
        assert rows[1].state == "running" and session.get(Job, rendering).state == "running"
        job = session.get(Job, capped)
        assert (job.state, job.error_reason) == ("failed", "chunk_failed")
        assert job.error_message == ("render chunk 0 (poses 0..1) was started 3 times without finishing; last attempt: "
                                     "worker gpu2@host/12 lost: no heartbeat for 11.0 s (lease 10 s)")
    # Only the handed-on chunk was sent.
    assert [task_id for _, task_id, _ in messages(redis_server)] == [f"{rendering}-chunk-000000"]
    with db.session() as session:  # its next worker's claim counts attempt 2 and sees why the first one ended
        claim = jobstate.claim_chunk(session, rendering, 0, "gpu3@host/13", later, LEASE_S)
    assert (claim.attempts, claim.last_error) == (2, rows[0].error_message)
    # A running chunk of a job that has ended (the API cancelled it) and whose worker is gone: marked cancelled.
    with db.session() as session:
        session.execute(update(Job).where(Job.id == rendering).values(state=JobState.cancelled.value))
    final = reconciler.run_once(now=later + timedelta(seconds=LEASE_S + 1))
    assert sorted(final.orphaned_chunks) == [f"{rendering}-chunk-000000", f"{rendering}-chunk-000001"]
    assert final.sent == 0


def test_a_fresh_claim_refuses_duplicates_and_a_redelivery_takes_over(db):
    now = utcnow()
    job_id = running_render(db, 1, now)
    with db.session() as session:
        assert jobstate.claim_chunk(session, job_id, 0, "w1@h/1", now, LEASE_S).attempts == 1
        # A duplicate message while w1 renders: refused, the chunk keeps one owner.
        assert jobstate.claim_chunk(session, job_id, 0, "w2@h/2", now + timedelta(seconds=1), LEASE_S) is None
        # The broker redelivered it (w1's connection died): w3 takes it over, and w1 can no longer renew or end it.
        assert jobstate.claim_chunk(session, job_id, 0, "w3@h/3", now, LEASE_S, redelivered=True).attempts == 2
        assert not jobstate.touch_chunk(session, job_id, 0, "w1@h/1", now)
        assert not jobstate.end_chunk(session, job_id, 0, JobState.succeeded, now, worker="w1@h/1")
        assert jobstate.end_chunk(session, job_id, 0, JobState.succeeded, now, worker="w3@h/3")


def test_lost_entry_stage_and_finaliser_messages_are_sent_again(settings, db, reconciler, redis_server):
    old = utcnow() - timedelta(seconds=60)
    queued = add_job(db, JobKind.nerf_train, ("nerf_train",), dispatched_at=old)
    never_dispatched = add_job(db, JobKind.nerf_train, ("nerf_train",), dispatched_at=None)  # left to the outbox
    pipeline = add_job(db, JobKind.pipeline, ("nerf_train", "poses", "render", "train_regressor"),
                       state=JobState.running.value, stage="poses", updated_at=old)
    with db.session() as session:
        session.execute(update(JobStage).where(JobStage.job_id == pipeline, JobStage.position == 0)
                        .values(state=JobState.succeeded.value))
    finishing = running_render(db, 2, old)
    with db.session() as session:
        for index in range(2):
            jobstate.claim_chunk(session, finishing, index, "w@h/1", old, LEASE_S)
            jobstate.end_chunk(session, finishing, index, JobState.succeeded, old)
        session.execute(update(Job).where(Job.id == finishing).values(updated_at=old))
    unplanned = add_job(db, JobKind.render, ("render",), state=JobState.running.value, stage="render", updated_at=old)
    with db.session() as session:
        session.execute(update(JobStage).where(JobStage.job_id == unplanned).values(state=JobState.running.value))

    report = reconciler.run_once()
    assert report.resent_jobs == [queued]
    assert sorted(report.resent_stages) == sorted([f"{pipeline}-poses", f"{finishing}-finalize", unplanned])
    sent = {(name, task_id) for name, task_id, _ in messages(redis_server)}
    assert sent == {("lens.nerf_train", queued), ("lens.poses", f"{pipeline}-poses"),
                    ("lens.finalize_render", f"{finishing}-finalize"), ("lens.plan_render", unplanned)}
    assert never_dispatched not in {task_id for _, task_id in sent}
    assert reconciler.run_once().sent == 0  # claimed: the same rows are not stale any more


def test_a_version_1_job_store_gains_the_chunk_lease(tmp_path):
    url = f"sqlite:///{tmp_path / 'v1.db'}"
    engine = create_engine(url)
    # A store of version 1 of the hand-written steps: revision 0001's tables but the chunks without heartbeat_at
    # (version 2 added it), and their own bookkeeping table instead of Alembic's.
    migrate(engine, "0001")
    with engine.begin() as connection:
        connection.execute(text("DROP TABLE alembic_version"))
        connection.execute(text("ALTER TABLE render_chunks DROP COLUMN heartbeat_at"))
        connection.execute(text("CREATE TABLE lens_schema (version INTEGER PRIMARY KEY, description VARCHAR(200), "
                                "applied_at DATETIME)"))
        connection.execute(text("INSERT INTO lens_schema VALUES (1, 'initial schema', '2026-01-01')"))
    assert "heartbeat_at" not in {column["name"] for column in inspect(engine).get_columns("render_chunks")}
    assert migrate(engine) == head_revision()  # stamped at the baseline 0001, then upgraded past it
    assert "heartbeat_at" in {column["name"] for column in inspect(engine).get_columns("render_chunks")}
    assert {"worker", "heartbeat_at"} <= {column["name"] for column in inspect(engine).get_columns("job_stages")}
    engine.dispose()


def test_the_reconciler_runs_alone_as_a_command(settings, db, redis_server):
    import subprocess
    import sys

    from farm_servers import REPO_ROOT

    job_id = running_render(db, 1, utcnow() - timedelta(seconds=60))
    env = {**os.environ, "LENS_DATABASE_URL": settings.database_url, "LENS_BROKER_URL": settings.broker_url,
           "LENS_DATA_DIR": str(settings.data_dir), "LENS_RECONCILE_GRACE_S": "5"}
    result = subprocess.run([sys.executable, "-m", "workers.reconciler", "--once"], cwd=REPO_ROOT, env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1])["resent_chunks"] == [chunk_task_id(job_id, 0)]
    assert [task_id for _, task_id, _ in messages(redis_server)] == [chunk_task_id(job_id, 0)]


def started_stage(db, kind: JobKind, stages: tuple[str, ...], worker: str, at, attempts: int = 1) -> str:
    """A job whose first stage `worker` started at `at` (its lease from then), started `attempts` times so far."""
    from services.domain import states

    job_id = add_job(db, kind, stages)
    with db.session() as session:
        assert states.mark_running(session, job_id, stages[0], at, worker)
        session.execute(update(Job).where(Job.id == job_id).values(attempts=attempts))
    return job_id


def stage_row(db, job_id: str) -> JobStage:
    with db.session() as session:
        stage = session.scalars(select(JobStage).where(JobStage.job_id == job_id).order_by(JobStage.position)).first()
        session.expunge(stage)
        return stage


def test_a_stage_whose_lease_lapsed_is_sent_again_or_fails_its_job_at_the_cap(settings, db, redis_server):
    reconciler = Reconciler(settings.model_copy(update={"stage_lease_s": LEASE_S}))
    now = utcnow()
    pipeline_stages = ("nerf_train", "poses", "render", "train_regressor")
    lost = started_stage(db, JobKind.nerf_train, ("nerf_train",), "gpu0@host/10", now)
    alive = started_stage(db, JobKind.nerf_train, ("nerf_train",), "gpu1@host/11", now)
    capped = started_stage(db, JobKind.pipeline, pipeline_stages, "gpu2@host/12", now, attempts=CAP)
    later = now + timedelta(seconds=LEASE_S + 1)
    with db.session() as session:  # gpu1 is alive: it renewed its lease just now
        assert jobstate.touch_stage(session, alive, "nerf_train", "gpu1@host/11", later)
    try:
        report = reconciler.run_once(now=later)
        assert report.lost_stages == [f"{lost}:nerf_train"] and report.failed_stages == [f"{capped}:nerf_train"]
        # 11 s since gpu0 started the stage, with a 10 s lease: back to queued and sent again, under the job's id.
        stage = stage_row(db, lost)
        assert (stage.state, stage.worker) == ("queued", None)
        assert stage.error_message == "worker gpu0@host/10 lost: no heartbeat for 11.0 s (stage lease 10 s)"
        assert [(name, task_id) for name, task_id, _ in messages(redis_server)] == [("lens.nerf_train", lost)]
        assert stage_row(db, alive).state == "running"
        with db.session() as session:
            job = session.get(Job, capped)
            assert (job.state, job.error_reason) == ("failed", "worker_lost")
            assert job.error_message == (
                "stage nerf_train was started 3 times and lost its worker each time (cap LENS_CHUNK_MAX_ATTEMPTS = 3); "
                "last: worker gpu2@host/12 lost: no heartbeat for 11.0 s (stage lease 10 s)")
            assert [s.state for s in job.stages] == ["failed", "cancelled", "cancelled", "cancelled"]
        # The next pass: the re-sent stage is queued with its message in the broker, nothing is sent twice.
        assert reconciler.run_once(now=later + timedelta(seconds=1)).sent == 0
    finally:
        reconciler.close()


def test_a_stage_past_its_wall_time_limit_fails_its_job_with_that_reason(settings, db, redis_server):
    from services.domain.vocabulary import Stage

    reconciler = Reconciler(settings.model_copy(update={
        "stage_lease_s": LEASE_S, "stage_wall_time_s": 1000.0, "stage_wall_time_limits": {Stage.poses: 100.0}}))
    now = utcnow()
    poses = started_stage(db, JobKind.poses, ("poses",), "cpu0@host/10", now)
    nerf = started_stage(db, JobKind.nerf_train, ("nerf_train",), "gpu0@host/11", now)
    # 111 s later: poses is past its 100 s limit by more than its 10 s lease; nerf_train is within its 1000 s.
    later = now + timedelta(seconds=100 + LEASE_S + 1)
    with db.session() as session:  # both workers are alive
        assert jobstate.touch_stage(session, poses, "poses", "cpu0@host/10", later)
        assert jobstate.touch_stage(session, nerf, "nerf_train", "gpu0@host/11", later)
    try:
        report = reconciler.run_once(now=later)
        assert report.overdue_stages == [f"{poses}:poses"] and report.sent == 0
        with db.session() as session:
            job = session.get(Job, poses)
            assert (job.state, job.error_reason, job.stages[0].state) == ("failed", "wall_time_exceeded", "failed")
            assert job.error_message == ("stage poses ran past its wall-time limit of 100 s (LENS_STAGE_WALL_TIME_S, "
                                         "LENS_STAGE_WALL_TIME_LIMITS): running for 111 s")
            assert session.get(Job, nerf).state == "running"
    finally:
        reconciler.close()
