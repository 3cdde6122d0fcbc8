"""Render planning, chunks and finalisation in-process: idempotent chunks, the attempt cap, exactly-once
finalising, and a dependency that failed. Real tasks, a real (tiny) NeRF-W checkpoint, SQLite and a local store."""

from __future__ import annotations

import json
import sys
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from sqlalchemy import select, update

from services.contracts import JobKind, JobState, Queue, TaskName
from services.db import RenderChunk, utcnow
from services.storage.keys import checkpoint_prefix, render_query_key, view_key
from workers.files import upload_folder

sys.path.insert(0, str(Path(__file__).resolve().parent))

from tiny_nerf import tiny_nerf_config  # noqa: E402

VIEWS, CHUNK = 8, 3  # chunks: poses 0..2, 3..5, 6..7
WIDTH, HEIGHT = 16, 12


@pytest.fixture
def nerf_job(workers, tmp_path_factory):
    """A succeeded nerf_train job whose checkpoint (2 iterations on a 16x12 toy world) is in the store."""
    from lens_core.datasets.toyworld import make_scene
    from lens_core.nerf.train import train_nerf

    scene = make_scene("outdoor", n_train=4, n_test=1, width=WIDTH, height=HEIGHT)
    folder = tmp_path_factory.mktemp("nerf") / "checkpoint"
    train_nerf(scene, tiny_nerf_config(), folder, device="cpu", progress=False)
    job_id = workers.add_job(JobKind.nerf_train.value, {"kind": "nerf_train", "scene_id": "none"}, ("nerf_train",),
                             state=JobState.succeeded.value)
    upload_folder(workers.store, folder, checkpoint_prefix(job_id), last=("checkpoint.json",))
    return job_id, scene.poses[:4]


def render_job(workers, nerf_job, depends_on=None) -> str:
    job_id, poses = nerf_job
    twice = np.concatenate([poses, poses])  # (8, 4, 4)
    request = {
        "kind": "render", "checkpoint": {"job_id": job_id, "uri": None}, "poses_job_id": None, "priority": 5,
        "poses": [{"matrix": pose.tolist(), "position": None, "quaternion": None} for pose in twice],
        "resolution": {"width": WIDTH, "height": HEIGHT}, "chunk_size": CHUNK,
        "appearance": {"mode": "interpolate", "embedding": None, "seed": 0},
    }
    return workers.add_job(JobKind.render.value, request, ("render",), depends_on=[depends_on or job_id])


def chunks(workers, job_id):
    with workers.db.session() as session:
        rows = session.scalars(select(RenderChunk).where(RenderChunk.job_id == job_id).order_by(RenderChunk.index))
        return [(row.index, row.first_pose, row.pose_count, row.state, row.attempts) for row in rows]


def test_plan_chunks_and_finalise(workers, nerf_job):
    job_id = render_job(workers, nerf_job)
    workers.run(TaskName.plan_render.value, job_id=job_id)
    assert chunks(workers, job_id) == [(0, 0, 3, "queued", 0), (1, 3, 3, "queued", 0), (2, 6, 2, "queued", 0)]
    assert workers.sent(Queue.gpu) == [("lens.render_chunk", {"job_id": job_id, "chunk_index": i}) for i in range(3)]
    query = json.loads(workers.store.get_bytes(render_query_key(job_id)))
    assert len(query["frames"]) == VIEWS and query["frames"][0]["intrinsics"]["width"] == WIDTH
    job = workers.job(job_id)
    assert (job.state, job.stage, job.progress_total, job.attempts) == ("running", "render", VIEWS, 1)

    workers.run(TaskName.render_chunk.value, job_id=job_id, chunk_index=0)
    first = {i: workers.store.get_bytes(view_key(job_id, i)) for i in range(3)}
    assert Image.open(workers.store.root / view_key(job_id, 0)).size == (WIDTH, HEIGHT)
    assert workers.job(job_id).progress_done == 3 and chunks(workers, job_id)[0][3:] == ("succeeded", 1)
    assert workers.sent(Queue.cpu) == []  # two chunks still to go: no finaliser yet

    # A redelivery of chunk 0 after a lost worker, with one of its views gone: only that view is rendered again,
    # to the same bytes; the others are left alone.
    before = {i: (workers.store.root / view_key(job_id, i)).stat().st_mtime_ns for i in (0, 2)}
    workers.store.delete(view_key(job_id, 1))
    with workers.db.session() as session:  # running, its worker silent for longer than the lease
        session.execute(update(RenderChunk).where(RenderChunk.job_id == job_id, RenderChunk.index == 0)
                        .values(state="running", heartbeat_at=utcnow() - timedelta(hours=1)))
    workers.run(TaskName.render_chunk.value, job_id=job_id, chunk_index=0)
    assert {i: workers.store.get_bytes(view_key(job_id, i)) for i in range(3)} == first
    assert {i: (workers.store.root / view_key(job_id, i)).stat().st_mtime_ns for i in (0, 2)} == before
    assert chunks(workers, job_id)[0][3:] == ("succeeded", 2)

    workers.run(TaskName.render_chunk.value, job_id=job_id, chunk_index=1)
    workers.run(TaskName.render_chunk.value, job_id=job_id, chunk_index=2)
    assert workers.sent(Queue.cpu) == [("lens.finalize_render", {"job_id": job_id})]
    workers.run(TaskName.finalize_render.value, job_id=job_id)
    job = workers.job(job_id)
    assert job.state == "succeeded" and job.stages[0].state == "succeeded" and job.progress_done == VIEWS
    manifest = workers.store.root / f"jobs/{job_id}/manifest.json"
    listed = {item["key"] for item in json.loads(manifest.read_text())["objects"]}
    assert {view_key(job_id, i) for i in range(VIEWS)} | {f"jobs/{job_id}/dataset.json"} <= listed
    written = manifest.stat().st_mtime_ns
    # The job store records what the job stores (its owner's stored-bytes quota): every file under jobs/{id}/,
    # the manifest included, summed from the folder here.
    stored = sum(path.stat().st_size for path in (workers.store.root / f"jobs/{job_id}").rglob("*") if path.is_file())
    assert stored > 0 and workers.job(job_id).artifact_bytes == stored

    # A second finaliser (a racing or redelivered one) changes nothing: the stage was finished exactly once.
    workers.run(TaskName.finalize_render.value, job_id=job_id)
    workers.run(TaskName.render_chunk.value, job_id=job_id, chunk_index=2)
    assert manifest.stat().st_mtime_ns == written and workers.job(job_id).state == "succeeded"
    assert workers.sent(Queue.cpu) == []


def test_a_chunk_over_its_attempt_cap_fails_the_job_naming_it(workers, nerf_job):
    job_id = render_job(workers, nerf_job)
    workers.run(TaskName.plan_render.value, job_id=job_id)
    # Chunk 1 was started twice (the cap in these tests) and its worker died both times.
    with workers.db.session() as session:
        session.execute(update(RenderChunk).where(RenderChunk.job_id == job_id, RenderChunk.index == 1)
                        .values(state="running", attempts=2, heartbeat_at=utcnow() - timedelta(hours=1)))
    workers.run(TaskName.render_chunk.value, job_id=job_id, chunk_index=1)
    job = workers.job(job_id)
    assert (job.state, job.error_reason) == ("failed", "chunk_failed")
    assert "render chunk 1 (poses 3..5) was started 2 times" in job.error_message
    assert "worker was lost" in job.error_message
    assert [row[3] for row in chunks(workers, job_id)] == ["cancelled", "failed", "cancelled"]
    workers.run(TaskName.render_chunk.value, job_id=job_id, chunk_index=0)  # a late chunk of a failed job
    assert workers.store.list(f"jobs/{job_id}/views/") == []


def test_a_failed_dependency_fails_the_job(workers, nerf_job):
    other = workers.add_job(JobKind.nerf_train.value, {}, ("nerf_train",), state=JobState.failed.value)
    job_id = render_job(workers, nerf_job, depends_on=other)
    workers.run(TaskName.plan_render.value, job_id=job_id)
    job = workers.job(job_id)
    assert (job.state, job.error_reason) == ("failed", "dependency_failed") and other in job.error_message
    assert job.stages[0].state == "failed" and chunks(workers, job_id) == []


def test_a_bad_appearance_is_an_input_error(workers, nerf_job):
    job_id = render_job(workers, nerf_job)
    with workers.db.session() as session:
        from services.db import Job

        job = session.get(Job, job_id)
        job.request = {**job.request, "appearance": {"mode": "fixed", "embedding": 99, "seed": 0}}
    workers.run(TaskName.plan_render.value, job_id=job_id)
    job = workers.job(job_id)
    assert (job.state, job.error_reason) == ("failed", "invalid_input")
    assert "fixed id 99 is not a training appearance id" in job.error_message


def test_a_chunk_whose_checkpoint_is_gone_fails_the_job_naming_the_chunk(workers, nerf_job):
    job_id = render_job(workers, nerf_job)
    workers.run(TaskName.plan_render.value, job_id=job_id)
    assert workers.store.delete_prefix(checkpoint_prefix(nerf_job[0])) >= 2
    workers.run(TaskName.render_chunk.value, job_id=job_id, chunk_index=0)
    job = workers.job(job_id)
    assert (job.state, job.error_reason) == ("failed", "invalid_input")
    assert job.error_message.startswith("render chunk 0 (poses 0..2) attempt 1: NerfCheckpointError")
    assert chunks(workers, job_id)[0][3:] == ("failed", 1)


@pytest.mark.parametrize("setting", ["trained", "density_grid"])
def test_render_workers_skip_with_the_occupancy_their_setting_names(workers, tmp_path, setting):
    # A checkpoint from the nerf_train stage holds the density grid; LENS_RENDER_OCCUPANCY decides whether a render
    # worker keeps the trained occupancy (the default) or installs the grid.
    from lens_core.datasets.toyworld import make_scene
    from lens_core.nerf.checkpoint import load_checkpoint
    from lens_core.nerf.config import OccupancyConfig, SamplingConfig
    from lens_core.nerf.density_grid import DensityGrid, install_occupancy
    from lens_core.stage_functions import train_nerf_stage
    from workers.runtime import WorkerServices

    scene = make_scene("outdoor", n_train=4, n_test=1, width=WIDTH, height=HEIGHT)
    marching = tiny_nerf_config().replace(sampling=SamplingConfig(strategy="marching", march_steps=32, march_block=8),
                                          occupancy=OccupancyConfig(enabled=True, resolution=8, update_every=1,
                                                                    warmup_updates=1))
    folder = train_nerf_stage(scene, marching, tmp_path / "checkpoint", device="cpu").result.checkpoint
    upload_folder(workers.store, folder, checkpoint_prefix("nerf-job"), last=("checkpoint.json",))
    services = WorkerServices(workers.settings.model_copy(update={"render_occupancy": setting}))
    try:
        renderer = services.renderers.get(checkpoint_prefix("nerf-job"))
    finally:
        services.close()
    expected = load_checkpoint(folder).model
    if setting == "density_grid":
        install_occupancy(expected, DensityGrid.load(folder))
    assert np.array_equal(renderer.model.occupancy.occupancy.numpy(), expected.occupancy.occupancy.numpy())
    assert np.array_equal(renderer.model.occupancy.density.numpy(), expected.occupancy.density.numpy())
