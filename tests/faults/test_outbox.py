"""The dispatch outbox, pass by pass: the reconciler (in this process, a real Redis on its own port, a SQLite job
store) sends a job's record that the API could not send, after the backoff, once; a record whose job ended is
closed unsent; a dead broker only moves the next attempt on. Time is moved by passing `now`."""

from __future__ import annotations

import json
from datetime import timedelta

import pytest
import redis
from faultfarm import RedisProcess
from sqlalchemy import select

from services.contracts import JobKind, JobPayload, JobState, TaskName
from services.db import Database, DispatchRecord, Job, JobStage, utcnow
from services.domain import outbox
from workers.reconciler import Reconciler, queue_keys
from workers.settings import WorkerSettings

RETRY_S, RETRY_MAX_S = 5.0, 30.0


@pytest.fixture(scope="module")
def redis_server(tmp_path_factory):
    server = RedisProcess(tmp_path_factory.mktemp("outbox-redis"))
    yield server
    server.stop()


def _settings(tmp_path, broker_url: str) -> WorkerSettings:
    return WorkerSettings(data_dir=tmp_path, database_url=f"sqlite:///{tmp_path / 'lens.db'}", broker_url=broker_url,
                          broker_timeout_s=0.3, dispatch_retry_s=RETRY_S, dispatch_retry_max_s=RETRY_MAX_S,
                          reconcile_grace_s=5.0)


@pytest.fixture
def settings(tmp_path, redis_server) -> WorkerSettings:
    with redis_server.client() as client:
        client.flushall()
    return _settings(tmp_path, redis_server.url)


@pytest.fixture
def db(settings):
    database = Database(settings.resolved_database_url)
    database.migrate()
    yield database
    database.dispose()


def add_job_with_record(db, now, state: JobState = JobState.queued, failures: int = 1) -> str:
    """A nerf_train job as the API leaves it when the broker refused its send `failures` times: queued, not
    dispatched, its entry task unsent in the outbox, due `RETRY_S` after the failure."""
    with db.session() as session:
        job = Job(kind=JobKind.nerf_train.value, state=state.value, request={}, request_hash="",
                  stages=[JobStage(position=0, name="nerf_train")])
        session.add(job)
        session.flush()
        values = outbox.record_values(job.id, TaskName.nerf_train, JobPayload(job_id=job.id).model_dump(mode="json"),
                                      job.id, 5, now, RETRY_S)
        session.add(DispatchRecord(**values))
        session.flush()
        outbox.mark_failed(session, job.id, "broker down", now, WorkerSettings(dispatch_retry_s=RETRY_S,
                                                                               dispatch_retry_max_s=RETRY_MAX_S)
                           .dispatch_retry_delay_s)
        for _ in range(failures - 1):
            outbox.mark_failed(session, job.id, "broker down", now, lambda n: RETRY_S * 2 ** (n - 1))
        return job.id


def record_of(db, job_id: str) -> DispatchRecord:
    with db.session() as session:
        record = session.scalars(select(DispatchRecord).where(DispatchRecord.job_id == job_id)).one()
        session.expunge(record)
        return record


def waiting_ids(redis_server) -> list[str]:
    ids = []
    with redis_server.client() as client:
        for queue in ("gpu", "cpu", "train"):
            for key in queue_keys(queue):
                ids.extend(json.loads(raw)["headers"]["id"] for raw in client.lrange(key, 0, -1))
    return sorted(ids)


def test_the_backoff_doubles_up_to_its_cap():
    settings = WorkerSettings(dispatch_retry_s=RETRY_S, dispatch_retry_max_s=RETRY_MAX_S)
    # 5 * 2 ** (failures - 1): 5, 10, 20, then the cap 30.
    assert [settings.dispatch_retry_delay_s(n) for n in (1, 2, 3, 4, 50)] == [5.0, 10.0, 20.0, 30.0, 30.0]
    with pytest.raises(ValueError, match="LENS_DISPATCH_RETRY_MAX_S"):
        WorkerSettings(dispatch_retry_s=10, dispatch_retry_max_s=5)


def test_an_unsent_record_is_sent_after_its_backoff_once(settings, db, redis_server, tmp_path):
    now = utcnow()
    job_id = add_job_with_record(db, now)
    record = record_of(db, job_id)
    assert (record.attempts, record.sent_at, record.next_attempt_at) == (1, None, now + timedelta(seconds=RETRY_S))

    # The broker is still down for this reconciler (a dead port): the send fails, the record waits 10 s more
    # (its second failure), and the pass itself fails on reading the broker.
    dead = Reconciler(_settings(tmp_path, "redis://127.0.0.1:9/0"))
    try:
        with pytest.raises(redis.ConnectionError):
            dead.run_once(now=now + timedelta(seconds=RETRY_S))
    finally:
        dead.close()
    record = record_of(db, job_id)
    assert record.attempts == 2 and record.sent_at is None and "could not send" in record.last_error
    assert record.next_attempt_at == now + timedelta(seconds=RETRY_S + 2 * RETRY_S)

    reconciler = Reconciler(settings)
    try:
        early = reconciler.run_once(now=now + timedelta(seconds=RETRY_S + 1))
        assert early.outbox_sent == [] and waiting_ids(redis_server) == []  # not due yet (15 s after the failure)
        due = reconciler.run_once(now=now + timedelta(seconds=3 * RETRY_S))
        assert due.outbox_sent == [job_id] and waiting_ids(redis_server) == [job_id]
        # Sent once: the record is closed and the job dispatched; the next passes send nothing.
        assert reconciler.run_once(now=now + timedelta(seconds=60)).sent == 0
    finally:
        reconciler.close()
    record = record_of(db, job_id)
    assert record.sent_at is not None and record.last_error is None
    with db.session() as session:
        assert session.get(Job, job_id).dispatched_at is not None
    assert waiting_ids(redis_server) == [job_id]


def test_a_record_whose_job_ended_is_closed_unsent(settings, db, redis_server):
    now = utcnow()
    cancelled = add_job_with_record(db, now, JobState.cancelled)
    reconciler = Reconciler(settings)
    try:
        report = reconciler.run_once(now=now + timedelta(seconds=RETRY_S))
    finally:
        reconciler.close()
    assert report.outbox_sent == [] and waiting_ids(redis_server) == []
    record = record_of(db, cancelled)
    assert record.sent_at is not None and record.last_error == "not sent: the job is cancelled"


def test_two_reconcilers_send_a_record_once(settings, db, redis_server):
    now = utcnow()
    job_id = add_job_with_record(db, now)
    first, second = Reconciler(settings), Reconciler(settings)
    try:
        at = now + timedelta(seconds=RETRY_S)
        with db.session() as session:
            due = outbox.due(session, at)
        # Both read the record as due; the first claim moves its next attempt on, so the second claim fails.
        with db.session() as session:
            assert outbox.claim(session, due[0], at, settings.dispatch_retry_delay_s)
        with db.session() as session:
            assert not outbox.claim(session, due[0], at, settings.dispatch_retry_delay_s)
        assert second.run_once(now=at).outbox_sent == []
        assert first.run_once(now=at + timedelta(seconds=2 * RETRY_S)).outbox_sent == [job_id]
    finally:
        first.close()
        second.close()
    assert waiting_ids(redis_server) == [job_id]


def test_a_dead_broker_costs_one_failed_send_a_pass(settings, db, tmp_path):
    now = utcnow()
    jobs = [add_job_with_record(db, now) for _ in range(3)]
    dead = Reconciler(_settings(tmp_path, "redis://127.0.0.1:9/0"))
    try:
        with pytest.raises(redis.ConnectionError):
            dead.run_once(now=now + timedelta(seconds=RETRY_S))
    finally:
        dead.close()
    # The first due record's send failed; the pass stopped there instead of waiting a timeout for each of the
    # three: the other two are still due, with their one failure from the API.
    attempts = sorted(record_of(db, job_id).attempts for job_id in jobs)
    assert attempts == [1, 1, 2]
