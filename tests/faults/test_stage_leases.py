"""Every stage holds a lease, has a wall-time limit and stops on a cancel: a gpu worker SIGKILLed in the middle of
NeRF-W training leaves a lease that lapses (6 s in the fault farm), the reconciler sends the stage again, and the
other gpu worker resumes it from its last stored checkpoint (not from step 0) and finishes it; a stage past its
wall-time limit fails with `wall_time_exceeded`; cancelling a running CoordiNet training frees the trainer within
seconds. Real processes: Redis, PostgreSQL, moto, uvicorn, workers (and a trainer started here)."""

from __future__ import annotations

import json
import re
import time

import pytest
from farm_harness import Farm, WorkerProcess
from faultfarm import NERF_CHECKPOINT_EVERY, STAGE_LEASE_S
from sqlalchemy import select
from test_cancel_stages import FREE_WITHIN_S, toy_scene_id, wait_for  # noqa: F401 (toy_scene_id: a fixture)

pytestmark = pytest.mark.slow

RESUMED_WITHIN_S = 120.0
"""The issue's bound, in the test settings: from the SIGKILL to the stage running again on another worker."""


def stage_row(farm: Farm, job_id: str):
    """The job's first stage row, straight from the job store."""
    from services.db import JobStage

    database = farm.database()
    try:
        with database.session() as session:
            stage = session.scalars(select(JobStage).where(JobStage.job_id == job_id)
                                    .order_by(JobStage.position)).first()
            session.expunge(stage)
            return stage
    finally:
        database.dispose()


def stored_counter(farm: Farm, resume: str, metadata: str, counter: str) -> int:
    """The step (or epoch) of the resume checkpoint under `resume` that `latest.json` names; 0 when there is none.
    Read from moto directly; a slot being rewritten is never the one named (workers.resume)."""
    from services.storage import ObjectNotFound

    store = farm.store(direct=True)
    try:
        slot = json.loads(store.get_bytes(f"{resume}latest.json"))["slot"]
        return int(json.loads(store.get_bytes(f"{resume}{slot}/{metadata}"))[counter])
    except ObjectNotFound:
        return 0


def test_a_sigkilled_nerf_train_resumes_from_its_last_checkpoint_and_finishes(farm, toy_scene_id):  # noqa: F811
    # 24 steps of the fast preset, a resume checkpoint every 8 (LENS_NERF_CHECKPOINT_EVERY): after steps 8 and 16.
    steps = 3 * NERF_CHECKPOINT_EVERY
    job_id = farm.submit({"kind": "nerf_train", "scene_id": toy_scene_id, "preset": "fast", "steps": steps})
    resume = f"jobs/{job_id}/resume/nerf_train/"
    wait_for(lambda: stored_counter(farm, resume, "checkpoint.json", "step"), 240, "the first resume checkpoint", farm)
    stage = stage_row(farm, job_id)
    victim = next(worker for worker in farm.gpu if worker.owns(stage.worker))
    survivors = [worker for worker in farm.gpu if worker is not victim]
    log_start = {worker.name: worker.log.stat().st_size for worker in survivors}
    victim.kill()
    killed_at = time.monotonic()
    stored_step = stored_counter(farm, resume, "checkpoint.json", "step")
    assert stored_step in (NERF_CHECKPOINT_EVERY, 2 * NERF_CHECKPOINT_EVERY)  # 8 or 16: a periodic one, not step 0

    # The lease lapses 6 s after the last renewal; the reconciler (every 0.5 s) requeues the stage and sends it; the
    # other gpu worker starts it: the job's second attempt of the stage.
    wait_for(lambda: farm.job(job_id)["attempts"] == 2, RESUMED_WITHIN_S, "the stage started again", farm)
    resumed_s = time.monotonic() - killed_at
    print(f"stage started again {resumed_s:.1f} s after the SIGKILL (lease {STAGE_LEASE_S:g} s)")
    assert STAGE_LEASE_S - 2 < resumed_s < RESUMED_WITHIN_S
    taker = next(worker for worker in survivors if worker.owns(stage_row(farm, job_id).worker))

    job = farm.wait_job(job_id, 300)
    assert job["state"] == "succeeded", f"{job}\n{farm.logs()}"
    log = taker.log.read_text(errors="replace")[log_start[taker.name]:]
    found = re.search(rf"job {job_id} nerf_train: resumed from step (\d+) of {steps}", log)
    assert found, log[-3000:]
    resumed_step = int(found.group(1))
    # It continued from the last stored checkpoint: at least the one read after the kill, never step 0.
    assert resumed_step >= stored_step > 0
    assert f"job {job_id} nerf_train: {steps} steps in" in log
    # The stage's own checkpoint holds every step; the resume folder is gone, and absent from the manifest.
    store = farm.store(direct=True)
    assert json.loads(store.get_bytes(f"jobs/{job_id}/checkpoint/checkpoint.json"))["step"] == steps
    assert farm.keys(resume) == []
    manifest = json.loads(store.get_bytes(f"jobs/{job_id}/manifest.json"))
    assert not [item["key"] for item in manifest["objects"] if "/resume/" in item["key"]]
    assert job["progress"] == {"done": steps, "total": steps, "fraction": 1.0}
    assert job["stages"][0]["state"] == "succeeded"


WALL_TIME_S = 15.0
"""The nerf_train wall-time limit of the worker in the test below (LENS_STAGE_WALL_TIME_LIMITS)."""


def test_a_stage_past_its_wall_time_limit_fails_with_that_reason(farm, toy_scene_id):  # noqa: F811
    farm.gpu[1].stop()  # one gpu worker, with the limit (the farm's fixture starts the other one again)
    worker = farm.gpu[0]
    worker.stop()
    worker.start({"LENS_STAGE_WALL_TIME_LIMITS": json.dumps({"nerf_train": WALL_TIME_S})})
    try:
        worker.wait_ready()
        log_start = worker.log.stat().st_size
        # 300,000 steps: hours on a CPU; the 15 s limit ends it.
        job_id = farm.submit({"kind": "nerf_train", "scene_id": toy_scene_id, "preset": "fast", "steps": 300_000})
        job = farm.wait_job(job_id, WALL_TIME_S + 90)
        assert job["state"] == "failed", f"{job}\n{farm.logs()}"
        assert job["error"]["reason"] == "wall_time_exceeded"
        assert job["error"]["message"] == (
            "stage nerf_train ran past its wall-time limit of 15 s (LENS_STAGE_WALL_TIME_S, "
            "LENS_STAGE_WALL_TIME_LIMITS)")
        stage = job["stages"][0]
        assert stage["state"] == "failed" and stage["error"] == job["error"]["message"]
        # The worker stopped itself at its next check after the limit: the step under way (about 2 s under load)
        # plus at most the 1 s cancel check interval.
        ran_s = (stage_row(farm, job_id).finished_at - stage_row(farm, job_id).started_at).total_seconds()
        print(f"stage ran {ran_s:.1f} s against a {WALL_TIME_S:g} s limit")
        assert WALL_TIME_S <= ran_s < WALL_TIME_S + 15
        log = worker.log.read_text(errors="replace")[log_start:]
        assert f"job {job_id} nerf_train: stopped at step" in log, log[-3000:]
        assert farm.keys(f"jobs/{job_id}/resume/") == [] and farm.keys(f"jobs/{job_id}/checkpoint/") == []
    finally:
        worker.stop()
        worker.start({"LENS_STAGE_WALL_TIME_LIMITS": "{}"})
        worker.wait_ready()


@pytest.fixture(scope="module")
def trainer(fault_farm_session):
    """A `lens trainer` (queue `train`) beside the fault farm, for the CoordiNet tests."""
    farm = fault_farm_session
    worker = WorkerProcess(farm.workdir, farm.worker_env, "train1", ["trainer"])
    worker.start()
    try:
        worker.wait_ready()
        yield worker
    finally:
        worker.stop()


def test_cancelling_a_running_train_regressor_frees_the_trainer(farm, toy_scene_id, trainer):  # noqa: F811
    # 300 epochs (LENS_MAX_REGRESSOR_EPOCHS) of one mini-batch of the 4 toy frames: minutes, unless the cancel stops it.
    body = {"kind": "train_regressor", "scene_id": toy_scene_id, "backbone": "mobilenet_v3_small", "batch_size": 4}
    long_id = farm.submit({**body, "epochs": 300})
    wait_for(lambda: farm.job(long_id)["progress"]["done"] >= 1, 180, "an epoch of training done", farm)
    log_start = trainer.log.stat().st_size
    next_id = farm.submit({**body, "epochs": 1})  # waits on the train queue behind the long one
    time.sleep(2.0)
    assert farm.job(next_id)["state"] == "queued" and farm.job(long_id)["state"] == "running"

    cancelled_at = time.monotonic()
    response = farm.http.post(f"/v1/jobs/{long_id}/cancel")
    assert response.status_code == 200, response.text
    wait_for(lambda: farm.job(next_id)["state"] != "queued", FREE_WITHIN_S, "the next training started", farm)
    freed_s = time.monotonic() - cancelled_at
    print(f"trainer free {freed_s:.2f} s after the cancel")
    assert freed_s < FREE_WITHIN_S

    assert farm.wait_job(next_id, 240)["state"] == "succeeded", farm.logs()
    long = farm.job(long_id)
    assert long["state"] == "cancelled" and long["stages"][0]["state"] == "cancelled"
    assert 1 <= long["progress"]["done"] < 300
    log = trainer.log.read_text(errors="replace")[log_start:]
    # Training stopped at its next step (should_stop) or epoch end (the progress report sees the cancel); the task
    # ended as cancelled, not as a failure or a retry; its resume checkpoint was removed and nothing else was stored.
    assert f"job {long_id} train_regressor: stopped: the job was cancelled" in log, log[-3000:]
    assert f"job {long_id} train_regressor failed" not in log and "retry" not in log, log[-3000:]
    assert farm.keys(f"jobs/{long_id}/") == []


def test_a_sigkilled_train_regressor_resumes_from_its_last_epoch_checkpoint(farm, toy_scene_id, trainer):  # noqa: F811
    # 30 epochs of one mini-batch each, a resume checkpoint after every epoch (LENS_REGRESSOR_CHECKPOINT_EVERY = 1).
    epochs = 30
    job_id = farm.submit({"kind": "train_regressor", "scene_id": toy_scene_id, "backbone": "mobilenet_v3_small",
                          "batch_size": 4, "epochs": epochs})
    resume = f"jobs/{job_id}/resume/train_regressor/"

    wait_for(lambda: stored_counter(farm, resume, "regress.json", "epoch") >= 2, 240, "a resume checkpoint of epoch 2",
             farm)
    trainer.kill()
    killed_at = time.monotonic()
    stored = stored_counter(farm, resume, "regress.json", "epoch")
    assert 2 <= stored < epochs
    log_start = trainer.log.stat().st_size
    trainer.start()  # the only trainer comes back; the stage is sent again once its 6 s lease lapsed
    trainer.wait_ready()
    wait_for(lambda: farm.job(job_id)["attempts"] == 2, RESUMED_WITHIN_S, "the stage started again", farm)
    assert time.monotonic() - killed_at < RESUMED_WITHIN_S

    job = farm.wait_job(job_id, 300)
    assert job["state"] == "succeeded", f"{job}\n{farm.logs()}"
    log = trainer.log.read_text(errors="replace")[log_start:]
    found = re.search(rf"job {job_id} train_regressor: resuming \S+ at epoch (\d+)", log)
    assert found, log[-3000:]
    assert int(found.group(1)) >= stored >= 2  # from the stored epoch, not from epoch 0
    metrics = json.loads(farm.store(direct=True).get_bytes(f"jobs/{job_id}/metrics.json"))
    assert metrics["epochs"] == epochs and len(metrics["history"]) == epochs  # the resumed run kept the history
    assert farm.keys(resume) == []
