"""The streaming trainer reads only finalised render chunks, and counts a re-rendered chunk once. A streaming
pipeline on the fault farm: the trainer starts beside the render stage; two chunks are held open by the fault hook
after their views are stored (`hold`: stored, not finalised); the trainer trains on what was finalised, never
fetches a held chunk's views, and waits before the final share of its steps; the worker holding one of them is
SIGKILLed and another worker finishes that chunk (its stored views skipped). The dataset versions list every chunk
once, the trainer's last epoch draws from exactly the planned views, and the first usable regressor checkpoint
existed before the last view landed. Real processes: Redis, PostgreSQL, moto, uvicorn, workers, a trainer."""

from __future__ import annotations

import json
import time

import pytest
from farm_harness import micro_pipeline_body
from test_cancel_stages import toy_scene_id, wait_for  # noqa: F401 (toy_scene_id: a fixture)
from test_stage_leases import trainer  # noqa: F401 (a fixture)

from services.storage.keys import view_key

pytestmark = pytest.mark.slow

VIEWS, CHUNK = 16, 4
HELD = (1, 2)
EPOCHS = 4
# 4 real frames + 16 planned views, batches of 4: ceil(20 / 4) = 5 steps per epoch, 20 in all. Final share 0.25:
# while views are missing the trainer may be at 15 * (4 + landed) / 20 steps (lens_core.regress.streaming). With
# chunks 1 and 2 held, at most chunks 0 and 3 (8 views) land: a budget of 15 * 12 / 20 = 9 steps, so epoch 1
# (ending at step 5) runs and epoch 2 (ending at 10) waits for the held chunks.


def streaming_body(scene_id: str) -> dict:
    body = micro_pipeline_body(scene_id, nerf_steps=4, views=VIEWS, size=(32, 24), chunk_size=CHUNK)
    body["regressor"] = {"backbone": "mobilenet_v3_small", "epochs": EPOCHS, "batch_size": 4,
                         "mode": "streaming", "final_share": 0.25}
    return body


def train_stage(job: dict) -> dict:
    return next(stage for stage in job["stages"] if stage["name"] == "train_regressor")


def trainer_has(trainer_cache, job_id: str, index: int) -> bool:  # noqa: F811
    """Whether the trainer's cache holds any view of chunk `index` (views `CHUNK * index` ...)."""
    return any((trainer_cache / "objects" / view_key(job_id, i)).exists()
               for i in range(index * CHUNK, (index + 1) * CHUNK))


def versions(farm, job_id: str) -> list[dict]:
    store = farm.store(direct=True)
    return [json.loads(store.get_bytes(key)) for key in sorted(farm.keys(f"jobs/{job_id}/dataset/versions/"))]


def test_the_trainer_reads_only_finalised_chunks_and_counts_a_rerendered_one_once(farm, toy_scene_id, trainer,  # noqa: F811
                                                                                   tmp_path):
    hold_dir = tmp_path / "holds"
    hold_dir.mkdir()
    for worker in farm.gpu:  # armed once the job id is known: the job waits in the queue meanwhile
        worker.stop()
    job_id = farm.submit(streaming_body(toy_scene_id))
    rules = ",".join(f"hold:{job_id}:{index}" for index in HELD)
    try:
        for worker in farm.gpu:
            worker.start(extra_env={"LENS_FAULT_INJECTION": rules, "LENS_FAULT_HOLD_DIR": str(hold_dir)})
        for worker in farm.gpu:
            worker.wait_ready()
        run_streaming_job(farm, job_id, hold_dir, farm.workdir / "train1-cache")
    finally:
        (hold_dir / "release-1").touch()
        (hold_dir / "release-2").touch()
        for worker in farm.gpu:
            worker.stop()
            worker.start(extra_env={"LENS_FAULT_INJECTION": "", "LENS_FAULT_HOLD_DIR": ""})


def run_streaming_job(farm, job_id: str, hold_dir, trainer_cache) -> None:
    # Both gpu workers end up holding chunks 1 and 2 (views stored, not finalised); chunk 0 is finalised, chunk 3
    # waits for a free worker (or lands too). The trainer runs epoch 1, then waits.
    def trainer_waits() -> bool:
        job = farm.job(job_id)
        assert job["state"] == "running", f"{job}\n{farm.logs()}"
        return train_stage(job)["progress"]["done"] >= 1 and all(
            farm.chunks(job_id)[i].state == "running" for i in HELD)

    wait_for(trainer_waits, 300, "the trainer past epoch 1 with chunks 1 and 2 held", farm)
    time.sleep(3.0)  # a few more polls of the stream
    job = farm.job(job_id)
    assert train_stage(job)["state"] == "running" and train_stage(job)["progress"]["done"] == 1
    assert job["stage"] == "render"  # rendering stays the job's current stage while the trainer runs beside it
    stored = set(farm.keys(f"jobs/{job_id}/views/"))
    for index in HELD:  # every view of a held chunk is stored, none reached the trainer
        assert {view_key(job_id, i) for i in range(index * CHUNK, (index + 1) * CHUNK)} <= stored
        assert not trainer_has(trainer_cache, job_id, index)
    assert all(index not in HELD for v in versions(farm, job_id) for index in [c["index"] for c in v["chunks"]])

    # SIGKILL the worker holding chunk 2: the reconciler hands the chunk on after its lease, the next attempt finds
    # its views stored, and finalises it.
    holder = farm.chunks(job_id)[2].worker
    killed = next(worker for worker in farm.gpu if worker.owns(holder))
    killed.kill()
    killed.start()
    (hold_dir / "release-2").touch()
    (hold_dir / "release-1").touch()
    job = farm.wait_job(job_id, 300)
    assert job["state"] == "succeeded", f"{job}\n{farm.logs()}"

    chunks = farm.chunks(job_id)
    assert chunks[2].attempts == 2, chunks  # the killed attempt and the one that finished it
    listed = versions(farm, job_id)
    final = listed[-1]
    # Each chunk is in the newest version once, with one version number; versions are 1..4 in finalising order.
    assert sorted(c["index"] for c in final["chunks"]) == [0, 1, 2, 3]
    assert sorted(c["version"] for c in final["chunks"]) == [1, 2, 3, 4]
    assert final["planned_views"] == VIEWS and final["planned_chunks"] == VIEWS // CHUNK
    store = farm.store(direct=True)
    metrics = json.loads(store.get_bytes(f"jobs/{job_id}/metrics.json"))
    history = metrics["history"]
    assert [r["steps"] for r in history] == [5, 10, 15, 20]  # the batch run's steps
    assert history[0]["synthetic_frames"] <= 2 * CHUNK  # at most chunks 0 and 3 were finalised in time
    assert history[-1]["synthetic_frames"] == VIEWS == metrics["synthetic_frames"]  # 16, not 20: chunk 2 once
    timeline = metrics["timeline"]
    assert timeline["mode"] == "streaming"
    assert timeline["first_checkpoint_at"] < timeline["last_view_at"] < timeline["finished_at"]
    assert timeline["dataset_versions"][-1] == 4
