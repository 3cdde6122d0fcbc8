"""The job state machine: every transition in the tables works from each of its from-states, and every other
from-state is refused without writing anything."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import select
from sqlalchemy.exc import StatementError

from services.db import Job, JobStage, utcnow
from services.domain import states
from services.domain.states import CHUNK_TRANSITIONS, JOB_TRANSITIONS, STAGE_TRANSITIONS, Transition
from services.domain.vocabulary import ErrorReason, JobKind, JobState, Stage

ALL_STATES = list(JobState)


def _job_transition(session, job_id: str, transition: Transition) -> bool:
    """Perform a job transition with the function the API, the workers and the reconciler call."""
    now = utcnow()
    if transition == Transition.start:
        return states.mark_running(session, job_id, None, now)
    if transition == Transition.succeed:
        return states.succeed_job(session, job_id, now)
    if transition == Transition.fail:
        return states.fail_job(session, job_id, None, ErrorReason.worker_error, "boom", now)
    if transition == Transition.cancel:
        return states.cancel_job(session, job_id, now)
    raise AssertionError(transition)


def test_the_tables_name_each_transition_once_and_nothing_leaves_a_terminal_state():
    assert set(JOB_TRANSITIONS) == {Transition.start, Transition.succeed, Transition.fail, Transition.cancel}
    assert set(STAGE_TRANSITIONS) == set(JOB_TRANSITIONS) | {Transition.requeue}  # a stage whose lease lapsed
    assert set(CHUNK_TRANSITIONS) == {Transition.claim, Transition.succeed, Transition.fail, Transition.cancel,
                                      Transition.requeue}
    for table in (JOB_TRANSITIONS, STAGE_TRANSITIONS, CHUNK_TRANSITIONS):
        for move in table.values():
            assert not move.sources & {JobState.succeeded, JobState.failed, JobState.cancelled}
    assert states.allowed(JOB_TRANSITIONS, JobState.queued, JobState.running)
    assert not states.allowed(JOB_TRANSITIONS, JobState.queued, JobState.succeeded)  # a job runs before it succeeds
    assert not states.allowed(JOB_TRANSITIONS, JobState.cancelled, JobState.running)


@pytest.mark.parametrize("transition", list(JOB_TRANSITIONS))
@pytest.mark.parametrize("source", ALL_STATES)
def test_every_job_transition_from_every_state(store, transition, source):
    job_id = store.add_job(JobKind.nerf_train, source)
    before = store.rows(job_id)
    with store.db.session() as session:
        done = _job_transition(session, job_id, transition)
    move = JOB_TRANSITIONS[transition]
    if source in move.sources:
        assert done
        assert store.states(job_id)[0] == move.target
    else:
        assert not done
        assert store.rows(job_id) == before  # refused: nothing written


def test_a_job_that_ends_cancels_its_active_stages_and_its_queued_chunks(store):
    job_id = store.add_job(JobKind.pipeline, JobState.running, JobState.queued)
    store.add_chunk(job_id, JobState.queued)
    with store.db.session() as session:
        assert states.mark_running(session, job_id, Stage.nerf_train, utcnow())
        assert states.finish_stage(session, job_id, Stage.nerf_train, Stage.poses, utcnow())
        assert states.mark_running(session, job_id, Stage.poses, utcnow())
        assert states.fail_job(session, job_id, Stage.poses, ErrorReason.invalid_input, "poses: bad", utcnow())
    job, stages, chunks = store.states(job_id)
    # nerf_train had succeeded and stays so; poses failed; render and train_regressor never ran.
    assert (job, stages, chunks) == (JobState.failed,
                                     [JobState.succeeded, JobState.failed, JobState.cancelled, JobState.cancelled],
                                     [JobState.cancelled])
    with store.db.session() as session:
        assert session.get(Job, job_id).error_reason == ErrorReason.invalid_input


@pytest.mark.parametrize("source", ALL_STATES)
def test_a_stage_succeeds_only_from_running_and_exactly_once(store, source):
    job_id = store.add_job(JobKind.render, JobState.running, source)
    before = store.rows(job_id)
    with store.db.session() as session:
        done = states.finish_stage(session, job_id, Stage.render, None, utcnow())
    if source in STAGE_TRANSITIONS[Transition.succeed].sources:
        assert done and store.states(job_id)[1] == [JobState.succeeded]
        with store.db.session() as session:
            assert not states.finish_stage(session, job_id, Stage.render, None, utcnow())  # a second finaliser
    else:
        assert not done and store.rows(job_id) == before


CHUNK_ENDS = {Transition.succeed: JobState.succeeded, Transition.fail: JobState.failed,
              Transition.cancel: JobState.cancelled, Transition.requeue: JobState.queued}


@pytest.mark.parametrize("transition", list(CHUNK_ENDS))
@pytest.mark.parametrize("source", ALL_STATES)
def test_a_running_chunk_ends_only_while_its_worker_owns_it(store, transition, source):
    job_id = store.add_job(JobKind.render, JobState.running)
    store.add_chunk(job_id, source, worker="w1")
    before = store.rows(job_id)
    with store.db.session() as session:
        stranger = states.end_chunk(session, job_id, 0, CHUNK_ENDS[transition], utcnow(), worker="w2")
    assert not stranger and store.rows(job_id) == before  # another worker's chunk is left alone
    with store.db.session() as session:
        done = states.end_chunk(session, job_id, 0, CHUNK_ENDS[transition], utcnow(), "why", worker="w1")
    if source == JobState.running:  # end_chunk ends a running chunk; a queued one is cancelled with its job
        assert source in CHUNK_TRANSITIONS[transition].sources
        assert done and store.states(job_id)[2] == [CHUNK_ENDS[transition]]
    else:
        assert not done and store.rows(job_id) == before


@pytest.mark.parametrize("source", ALL_STATES)
def test_a_chunk_is_claimed_when_queued_or_when_its_worker_is_lost(store, source):
    job_id = store.add_job(JobKind.render, JobState.running)
    store.add_chunk(job_id, source, heartbeat_age_s=5.0)
    before = store.rows(job_id)
    with store.db.session() as session:
        live = states.claim_chunk(session, job_id, 0, "w2", utcnow(), lease_s=60.0)  # heartbeat 5 s old, lease 60
    if source == JobState.queued:
        assert live is not None and live.attempts == 1
        return
    assert live is None and store.rows(job_id) == before  # a running chunk whose worker lives keeps its owner
    with store.db.session() as session:
        lost = states.claim_chunk(session, job_id, 0, "w2", utcnow(), lease_s=1.0)  # 5 s > the 1 s lease
    if source in CHUNK_TRANSITIONS[Transition.claim].sources:
        assert lost is not None and store.states(job_id)[2] == [JobState.running]
    else:
        assert lost is None and store.rows(job_id) == before


@pytest.mark.parametrize("target", [JobState.queued, JobState.failed, JobState.cancelled])
def test_the_reconciler_moves_a_lost_chunk_once(store, target):
    job_id = store.add_job(JobKind.render, JobState.running)
    store.add_chunk(job_id, JobState.running, heartbeat_age_s=120.0)
    now = utcnow()
    cutoff = now - timedelta(seconds=60)  # lease 60 s; the heartbeat is 120 s old
    with store.db.session() as session:
        assert states.end_lost_chunk(session, job_id, 0, target, cutoff, now, "worker w1 lost")
    before = store.rows(job_id)
    with store.db.session() as session:  # a second reconciler: the heartbeat is now fresh, or the chunk ended
        assert not states.end_lost_chunk(session, job_id, 0, target, cutoff, now, "worker w1 lost")
    assert store.states(job_id)[2] == [target] and store.rows(job_id) == before


def test_a_word_outside_the_vocabulary_is_refused_by_the_column(store):
    job_id = store.add_job(JobKind.nerf_train, JobState.queued)
    with pytest.raises(StatementError, match="'exploded' is not a JobState"):
        with store.db.session() as session:
            session.get(Job, job_id).state = "exploded"
    with store.db.session() as session:
        assert session.get(Job, job_id).state is JobState.queued  # read back as the enum


def _stage(store, job_id: str) -> JobStage:
    with store.db.session() as session:
        stage = session.scalars(select(JobStage).where(JobStage.job_id == job_id)).one()
        session.expunge(stage)
        return stage


def _age_stage(store, job_id: str, heartbeat_age_s: float, started_age_s: float | None = None) -> None:
    """Back-date the stage's heartbeat (and start): a test stand-in for a worker gone silent that long."""
    with store.db.session() as session:
        stage = session.scalars(select(JobStage).where(JobStage.job_id == job_id)).one()
        stage.heartbeat_at = utcnow() - timedelta(seconds=heartbeat_age_s)
        if started_age_s is not None:
            stage.started_at = utcnow() - timedelta(seconds=started_age_s)


def test_a_started_stage_holds_a_lease_only_its_worker_renews(store):
    job_id = store.add_job(JobKind.nerf_train, JobState.queued)
    with store.db.session() as session:
        assert states.mark_running(session, job_id, Stage.nerf_train, utcnow(), worker="w1")
    started = _stage(store, job_id)
    assert (started.state, started.worker) == (JobState.running, "w1") and started.heartbeat_at is not None
    _age_stage(store, job_id, 30.0)
    with store.db.session() as session:
        assert not states.touch_stage(session, job_id, Stage.nerf_train, "w2", utcnow())  # not w2's lease
        assert states.touch_stage(session, job_id, Stage.nerf_train, "w1", utcnow())
    assert (utcnow() - _stage(store, job_id).heartbeat_at).total_seconds() < 5  # renewed: 30 s old before
    with store.db.session() as session:
        assert states.cancel_job(session, job_id, utcnow())
        assert not states.touch_stage(session, job_id, Stage.nerf_train, "w1", utcnow())  # the stage ended


@pytest.mark.parametrize("target", [JobState.queued, JobState.failed])
def test_the_reconciler_moves_a_stage_whose_lease_lapsed_once(store, target):
    job_id = store.add_job(JobKind.nerf_train, JobState.queued)
    with store.db.session() as session:
        assert states.mark_running(session, job_id, Stage.nerf_train, utcnow(), worker="w1")
    now = utcnow()
    cutoff = now - timedelta(seconds=60)  # lease 60 s
    _age_stage(store, job_id, 30.0)  # 30 s old: the lease holds, nothing moves
    before = store.rows(job_id)
    with store.db.session() as session:
        assert not states.end_lost_stage(session, job_id, Stage.nerf_train, target, cutoff, now, "lost")
    assert store.rows(job_id) == before
    _age_stage(store, job_id, 120.0)  # 120 s > the 60 s lease: its worker is lost
    with store.db.session() as session:
        assert states.end_lost_stage(session, job_id, Stage.nerf_train, target, cutoff, now, "worker w1 lost")
    moved = store.rows(job_id)
    with store.db.session() as session:  # a second reconciler: the heartbeat is fresh now, or the stage ended
        assert not states.end_lost_stage(session, job_id, Stage.nerf_train, target, cutoff, now, "worker w1 lost")
    assert store.rows(job_id) == moved
    stage = _stage(store, job_id)
    assert (stage.state, stage.worker, stage.error_message) == (target, None, "worker w1 lost")
    if target == JobState.queued:  # sent again: the next start is one more attempt of the job's stage
        with store.db.session() as session:
            assert states.mark_running(session, job_id, Stage.nerf_train, utcnow(), worker="w2")
            assert session.get(Job, job_id).attempts == 2
        assert _stage(store, job_id).worker == "w2"


def test_a_stage_without_a_heartbeat_is_not_taken_for_lost(store):
    job_id = store.add_job(JobKind.nerf_train, JobState.running)  # running from before stages had leases
    now = utcnow()
    before = store.rows(job_id)
    with store.db.session() as session:
        assert not states.end_lost_stage(session, job_id, Stage.nerf_train, JobState.queued, now, now, "lost")
    assert store.rows(job_id) == before


def test_a_stage_past_its_wall_time_fails_its_job_with_that_reason(store):
    job_id = store.add_job(JobKind.nerf_train, JobState.queued)
    with store.db.session() as session:
        assert states.mark_running(session, job_id, Stage.nerf_train, utcnow(), worker="w1")
    _age_stage(store, job_id, 1.0, started_age_s=100.0)  # started 100 s ago
    now = utcnow()
    with store.db.session() as session:  # a 200 s limit: started 100 s ago is within it
        assert not states.fail_overdue_stage(session, job_id, Stage.nerf_train, now - timedelta(seconds=200),
                                             "too long", now)
    with store.db.session() as session:  # a 50 s limit: 100 s is past it
        assert states.fail_overdue_stage(session, job_id, Stage.nerf_train, now - timedelta(seconds=50),
                                         "stage nerf_train ran past its wall-time limit of 50 s", now)
    assert store.states(job_id)[:2] == (JobState.failed, [JobState.failed])
    with store.db.session() as session:
        job = session.get(Job, job_id)
        assert job.error_reason == ErrorReason.wall_time_exceeded
        assert job.error_message == "stage nerf_train ran past its wall-time limit of 50 s"
