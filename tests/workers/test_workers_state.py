"""Job state transitions: each is one conditional UPDATE, so a cancel is never overwritten and a stage finishes
exactly once; the pipeline entry and a redelivered stage send the right next task."""

from __future__ import annotations

from sqlalchemy import update

from services.contracts import PIPELINE_STAGES, JobKind, JobState, Queue, TaskName
from services.db import Job, JobStage, RenderChunk, utcnow
from workers import jobstate
from workers.render_cache import RenderCache


def test_a_stage_finishes_exactly_once(workers):
    job_id = workers.add_job(JobKind.render.value, {}, ("render",))
    with workers.db.session() as session:
        assert jobstate.mark_running(session, job_id, "render", utcnow())
    outcomes = []
    for _ in range(2):  # two finalisers, one after the other's commit
        with workers.db.session() as session:
            outcomes.append(jobstate.finish_stage(session, job_id, "render", None, utcnow()))
    assert outcomes == [True, False]


def test_a_cancel_is_never_overwritten(workers):
    job_id = workers.add_job(JobKind.nerf_train.value, {}, ("nerf_train",))
    with workers.db.session() as session:
        assert jobstate.mark_running(session, job_id, "nerf_train", utcnow())
        session.execute(update(Job).where(Job.id == job_id).values(state=JobState.cancelled.value))  # the API
        session.execute(update(JobStage).where(JobStage.job_id == job_id).values(state=JobState.cancelled.value))
    with workers.db.session() as session:
        assert not jobstate.mark_running(session, job_id, "nerf_train", utcnow())
        assert not jobstate.finish_stage(session, job_id, "nerf_train", None, utcnow())
        assert not jobstate.succeed_job(session, job_id, utcnow())
        assert not jobstate.fail_job(session, job_id, "nerf_train", "worker_error", "late", utcnow())
    job = workers.job(job_id)
    assert (job.state, job.error_reason, job.attempts) == ("cancelled", None, 1)


def test_claiming_a_chunk_counts_attempts(workers):
    job_id = workers.add_job(JobKind.render.value, {}, ("render",))
    with workers.db.session() as session:
        assert jobstate.ensure_chunks(session, job_id, pose_count=10, chunk_size=4) == 3  # 4 + 4 + 2 poses
    with workers.db.session() as session:
        assert jobstate.ensure_chunks(session, job_id, pose_count=10, chunk_size=4) == 3  # kept, not doubled
        first = jobstate.claim_chunk(session, job_id, 2, "w1", utcnow(), lease_s=60)
    assert (first.first_pose, first.pose_count, first.attempts, first.last_error) == (8, 2, 1, None)
    with workers.db.session() as session:  # the worker was lost; the broker hands the chunk to another one
        again = jobstate.claim_chunk(session, job_id, 2, "w2", utcnow(), lease_s=60, redelivered=True)
        assert again.attempts == 2
        assert jobstate.end_chunk(session, job_id, 2, JobState.succeeded, utcnow())
        assert jobstate.claim_chunk(session, job_id, 2, "w3", utcnow(), lease_s=60) is None  # finished stays so
        assert jobstate.unfinished_chunks(session, job_id) == 2
        worker = session.get(RenderChunk, 3).worker
    assert worker == "w2"


def test_the_pipeline_entry_sends_the_first_stage(workers):
    job_id = workers.add_job(JobKind.pipeline.value, {}, PIPELINE_STAGES)
    workers.run(TaskName.pipeline.value, job_id=job_id)
    job = workers.job(job_id)
    assert (job.state, job.stage, job.attempts) == ("running", "nerf_train", 0)  # nerf_train has not started yet
    assert workers.sent(Queue.gpu) == [("lens.nerf_train", {"job_id": job_id})]


def test_a_redelivered_stage_that_had_finished_sends_the_next_one_again(workers):
    # The poses stage succeeded but its worker died before sending the render stage: a redelivery sends it.
    job_id = workers.add_job(JobKind.pipeline.value, {}, PIPELINE_STAGES, state=JobState.running.value)
    with workers.db.session() as session:
        session.execute(update(JobStage).where(JobStage.job_id == job_id, JobStage.position < 2)
                        .values(state=JobState.succeeded.value))
    workers.run(TaskName.poses.value, job_id=job_id)
    assert workers.sent(Queue.cpu) == [("lens.plan_render", {"job_id": job_id})]
    with workers.db.session() as session:  # once render has started, a redelivery sends nothing
        session.execute(update(JobStage).where(JobStage.job_id == job_id, JobStage.name == "render")
                        .values(state=JobState.running.value))
    workers.run(TaskName.poses.value, job_id=job_id)
    assert workers.sent(Queue.cpu) == []


def test_render_cache_drops_the_least_recently_used():
    loaded = []
    cache = RenderCache(2, lambda key: loaded.append(key) or key.upper())
    assert [cache.get(key) for key in ("a", "b", "a", "c", "b")] == ["A", "B", "A", "C", "B"]
    # a, b loaded; a hit (b is now oldest); c evicts b; b is loaded again and evicts a.
    assert loaded == ["a", "b", "c", "b"] and "a" not in cache and len(cache) == 2
    assert (cache.stats.hits, cache.stats.loads, cache.stats.evictions) == (1, 4, 2)


def test_a_running_stage_holds_a_lease_its_keeper_renews_until_the_stage_ends(workers):
    import time

    from services.domain.states import cancel_job
    from workers.leases import StageLeaseKeeper

    job_id = workers.add_job(JobKind.nerf_train.value, {}, ("nerf_train",))
    with workers.db.session() as session:
        assert jobstate.mark_running(session, job_id, "nerf_train", utcnow(), "gpu1@host/7")
    started = workers.job(job_id).stages[0].heartbeat_at
    # A 0.4 s lease is renewed every 0.1 s: after 0.5 s the heartbeat is newer than the start and under 0.4 s old.
    with StageLeaseKeeper(workers.db, job_id, "nerf_train", "gpu1@host/7", lease_s=0.4) as lease:
        time.sleep(0.5)
        renewed = workers.job(job_id).stages[0].heartbeat_at
        assert renewed > started and (utcnow() - renewed).total_seconds() < 0.4 and not lease.lost.is_set()
        with workers.db.session() as session:  # the API cancels the job: its stage ends, the lease is not renewed
            assert cancel_job(session, job_id, utcnow())
        deadline = time.monotonic() + 5
        while not lease.lost.is_set() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert lease.lost.is_set()
    assert workers.job(job_id).stages[0].state == "cancelled"


def test_stage_wall_time_limits_come_from_the_settings_and_bad_values_fail_naming_the_field(monkeypatch):
    import pytest
    from pydantic import ValidationError

    from workers.settings import load_worker_settings

    monkeypatch.setenv("LENS_STAGE_WALL_TIME_S", "7200")
    monkeypatch.setenv("LENS_STAGE_WALL_TIME_LIMITS", '{"nerf_train": 43200}')
    settings = load_worker_settings()
    # nerf_train has its own limit; every other stage gets the default of LENS_STAGE_WALL_TIME_S.
    assert (settings.wall_time_s("nerf_train"), settings.wall_time_s("poses")) == (43200.0, 7200.0)
    for name, value, field in [("LENS_STAGE_WALL_TIME_S", "0", "stage_wall_time_s"),
                               ("LENS_STAGE_WALL_TIME_LIMITS", '{"nerf": 60}', "stage_wall_time_limits.nerf"),
                               ("LENS_STAGE_WALL_TIME_LIMITS", '{"poses": -1}', "stage_wall_time_limits.poses"),
                               ("LENS_STAGE_LEASE_S", "-5", "stage_lease_s"),
                               ("LENS_NERF_CHECKPOINT_EVERY", "0", "nerf_checkpoint_every")]:
        with monkeypatch.context() as patch:
            patch.setenv(name, value)
            with pytest.raises(ValidationError, match=field.replace(".", r"\.")):
                load_worker_settings()


def test_a_resume_checkpoint_is_read_from_the_last_complete_slot(tmp_path):
    import json

    from services.storage.local import LocalStore
    from workers.resume import ResumeCheckpoint

    store = LocalStore(tmp_path / "store")
    saver = ResumeCheckpoint(store, "job-1", "nerf_train", "checkpoint.json")
    assert not ResumeCheckpoint(store, "job-1", "nerf_train", "checkpoint.json").fetch(tmp_path / "none")
    for step in (8, 16):
        folder = tmp_path / f"step-{step}"
        folder.mkdir()
        (folder / "model.safetensors").write_bytes(bytes([step]) * 4)
        (folder / "checkpoint.json").write_text(json.dumps({"step": step}))
        saver.save(folder)
    # Step 8 went to slot a, step 16 to slot b; latest.json names b.
    assert json.loads(store.get_bytes("jobs/job-1/resume/nerf_train/latest.json")) == {"slot": "b"}
    # A worker killed while it rewrites slot a (its metadata not written yet) leaves b named and whole.
    store.delete("jobs/job-1/resume/nerf_train/a/checkpoint.json")
    store.put_bytes("jobs/job-1/resume/nerf_train/a/model.safetensors", b"half")
    resumed = tmp_path / "resumed"
    assert ResumeCheckpoint(store, "job-1", "nerf_train", "checkpoint.json").fetch(resumed)
    assert json.loads((resumed / "checkpoint.json").read_text()) == {"step": 16}
    assert (resumed / "model.safetensors").read_bytes() == bytes([16]) * 4
    saver.drop()
    assert store.list("jobs/job-1/") == []


def test_a_finalised_chunk_gets_one_dataset_version_and_a_beside_stage_leaves_the_current_one(workers):
    job_id = workers.add_job(JobKind.pipeline.value, {}, PIPELINE_STAGES)
    with workers.db.session() as session:
        assert jobstate.mark_running(session, job_id, "render", utcnow())
        jobstate.ensure_chunks(session, job_id, pose_count=12, chunk_size=4)  # chunks 0, 1, 2 of 4 poses
        for index in (2, 0):
            jobstate.claim_chunk(session, job_id, index, "w1", utcnow(), lease_s=60)
        assert jobstate.version_chunk(session, job_id, 2) is None  # running: not finalised, no version
        assert jobstate.end_chunk(session, job_id, 2, JobState.succeeded, utcnow())
        assert jobstate.end_chunk(session, job_id, 0, JobState.succeeded, utcnow())
    with workers.db.session() as session:
        # Versions in the order chunks were finalised: chunk 2 first (1), then chunk 0 (2); a second call (a
        # redelivered message, the worker that re-rendered it) keeps the version the chunk has.
        assert [jobstate.version_chunk(session, job_id, i) for i in (2, 0, 2)] == [1, 2, 1]
        assert jobstate.latest_dataset_version(session, job_id) == 2
        assert [(c.index, c.version) for c in jobstate.versioned_chunks(session, job_id, 1)] == [(2, 1)]
        assert [(c.index, c.version) for c in jobstate.versioned_chunks(session, job_id, 2)] == [(2, 1), (0, 2)]
        assert jobstate.ledger_size(session, job_id) == jobstate.LedgerSize(chunks=3, views=12)
        # The streaming trainer starts beside rendering: the job's stage, attempts and progress stay rendering's.
        jobstate.set_progress(session, job_id, "render", 8, 12)
        assert jobstate.mark_running(session, job_id, "train_regressor", utcnow(), current=False)
        jobstate.set_progress(session, job_id, "train_regressor", 1, 30)
    job = workers.job(job_id)
    assert (job.stage, job.attempts, job.progress_done, job.progress_total) == ("render", 1, 8, 12)
    with workers.db.session() as session:
        assert jobstate.stage_state(session, job_id, "train_regressor") == JobState.running
