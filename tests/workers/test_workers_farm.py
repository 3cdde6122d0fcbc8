"""The farm end to end, as real processes started from docker-compose.yml by the native launcher
(tests/compose_launcher.py): the create-bucket job, the api under uvicorn, gpu-worker-0 and gpu-worker-1, the
cpu-worker and the trainer, each with its compose command and environment, on a test-owned Redis, a scratch
PostgreSQL database and moto's S3 server over HTTP. A `pipeline` job on a micro toy world goes from upload to a
trained CoordiNet; a render job is cancelled half-way."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from farm_harness import ComposeServices, Farm, FarmOptions, micro_pipeline_body, scene_archive  # noqa: E402

from lens_core.cameras import opengl_to_opencv  # noqa: E402
from lens_core.datasets.cambridge import read_pose_lines  # noqa: E402
from lens_core.localizer import OnnxLocalizer  # noqa: E402
from services.db import RenderChunk  # noqa: E402
from services.storage.keys import regressor_key, view_key  # noqa: E402

pytestmark = pytest.mark.slow

TRAIN_FRAMES, TEST_FRAMES = 8, 4
VIRTUAL_VIEWS, CHUNK_SIZE = 16, 4
PIPELINE_TIMEOUT_S = 300  # the trainer now also exports regressor.onnx: 10-100 s on 2 shared cores
GPU_WORKERS = ("gpu-worker-0", "gpu-worker-1")
COMPOSE_FARM = FarmOptions(redis="private", database="postgres", storage="s3", compose=ComposeServices(
    services=("create-bucket", "api", *GPU_WORKERS, "cpu-worker", "trainer"),
    workers=(*GPU_WORKERS, "cpu-worker", "trainer"), profiles=("multi-gpu",)))
"""tests/farm_harness.py's farm with its api and workers from docker-compose.yml (the one-shot create-bucket job,
gpu-worker-1 in profile multi-gpu), on a test-owned Redis, a scratch PostgreSQL database (the compose file's
postgres) and moto (its seaweedfs; the compose storage URL must be s3://lens-farm/farm)."""


def pipeline_body(scene_id: str) -> dict:
    """A micro pipeline: 4 NeRF steps, 16 virtual cameras on a coarse density grid, 32x24 views in chunks of 4,
    one epoch of a MobileNet CoordiNet."""
    return micro_pipeline_body(scene_id, nerf_steps=4, views=VIRTUAL_VIEWS, size=(32, 24), chunk_size=CHUNK_SIZE)


@pytest.fixture(scope="module")
def farm(tmp_path_factory):
    with Farm(tmp_path_factory.mktemp("farm"), COMPOSE_FARM) as farm:
        yield farm


@pytest.fixture(scope="module")
def scene_id(farm, tmp_path_factory):
    from lens_core.datasets.toyworld import make_scene, write_scene

    folder = tmp_path_factory.mktemp("toyworld")
    write_scene(make_scene("outdoor", n_train=TRAIN_FRAMES, n_test=TEST_FRAMES, width=32, height=24), folder,
                progress=False)
    scene_id = farm.upload_scene(scene_archive(folder), "micro-toyworld")
    scene = farm.wait_scene(scene_id)
    assert scene["validation"]["status"] == "valid", scene
    return scene_id


@pytest.fixture(scope="module")
def pipeline_job(farm, scene_id):
    started = time.monotonic()
    job_id = farm.submit(pipeline_body(scene_id))
    job = farm.wait_job(job_id, PIPELINE_TIMEOUT_S)
    assert job["state"] == "succeeded", f"{job}\n{farm.logs()}"
    job["wall_s"] = time.monotonic() - started
    return job


def test_scene_validation_fills_the_record(farm, scene_id):
    scene = farm.http.get(f"/v1/scenes/{scene_id}").json()
    assert scene["frames"] == TRAIN_FRAMES + TEST_FRAMES
    assert scene["split_sizes"] == {"train": TRAIN_FRAMES, "test": TEST_FRAMES}
    assert scene["metric_scale"] == 1.0
    # The outdoor toy world's cameras walk at eye height, 1.6 m, on the ground plane z = 0.
    assert scene["bounds"]["min"][2] == pytest.approx(1.6) and scene["bounds"]["max"][2] == pytest.approx(1.6)


def test_pipeline_renders_every_view_once_and_trains_coordinet(farm, pipeline_job):
    job_id = pipeline_job["id"]
    assert [stage["state"] for stage in pipeline_job["stages"]] == ["succeeded"] * 4
    assert pipeline_job["stage"] == "train_regressor" and pipeline_job["error"] is None
    render_stage = pipeline_job["stages"][2]
    assert render_stage["progress"]["done"] == render_stage["progress"]["total"] == VIRTUAL_VIEWS

    # Every rendered view is in S3 exactly once, under its deterministic key, and nothing else is under views/.
    view_keys = farm.keys(f"jobs/{job_id}/views/")
    assert sorted(view_keys) == [view_key(job_id, i) for i in range(VIRTUAL_VIEWS)]

    # The manifest lists them with the poses the poses stage chose.
    store = farm.store()
    pose_query = json.loads(store.get_bytes(f"jobs/{job_id}/poses.json"))
    planned = np.array([frame["c2w"] for frame in pose_query["frames"]])  # (16, 4, 4)
    assert planned.shape == (VIRTUAL_VIEWS, 4, 4)
    dataset = json.loads(store.get_bytes(f"jobs/{job_id}/dataset.json"))
    synthetic = dataset["metadata"]["synthetic"]
    assert [frame["key"] for frame in synthetic["frames"]] == [view_key(job_id, i) for i in range(VIRTUAL_VIEWS)]
    np.testing.assert_allclose(np.array([frame["c2w"] for frame in synthetic["frames"]]), planned, atol=1e-12)
    listed = {item["key"] for item in dataset["objects"]}
    assert listed >= set(view_keys) | {f"jobs/{job_id}/transforms.json", f"jobs/{job_id}/virtual_poses.txt"}
    transforms = json.loads(store.get_bytes(f"jobs/{job_id}/transforms.json"))
    assert [frame["file_path"] for frame in transforms["frames"]] == [f"views/{i:06d}.png" for i in range(16)]
    from_json = np.stack([opengl_to_opencv(np.array(frame["transform_matrix"])) for frame in transforms["frames"]])
    np.testing.assert_allclose(from_json, planned, atol=1e-9)
    cambridge = farm.workdir / "virtual_poses.txt"
    cambridge.write_bytes(store.get_bytes(f"jobs/{job_id}/virtual_poses.txt"))
    np.testing.assert_allclose(np.stack([pose for _, _, pose in read_pose_lines(cambridge)]), planned, atol=1e-6)
    real = dataset["metadata"]["real"]
    assert len(real["splits"]["train"]) == TRAIN_FRAMES and len(real["splits"]["test"]) == TEST_FRAMES

    # The trainer stored its metrics, evaluated on the scene's 4 test frames, trained on 8 real + 16 synthetic.
    metrics = json.loads(store.get_bytes(f"jobs/{job_id}/metrics.json"))
    assert metrics["frames"] == TEST_FRAMES and metrics["split"] == "test"
    assert metrics["real_frames"] == TRAIN_FRAMES and metrics["synthetic_frames"] == VIRTUAL_VIEWS
    assert np.isfinite(metrics["median_translation_m"]) and 0 <= metrics["median_rotation_deg"] <= 180
    artifacts = {item["name"]: item["kind"] for item in farm.http.get(f"/v1/jobs/{job_id}/artifacts").json()["items"]}
    assert artifacts["regressor/regress.safetensors"] == "regressor" and artifacts["plots/error_cdf.png"] == "plot"
    # Beside the checkpoint, its ONNX export, describing the job's scene and the test metrics.
    assert artifacts["regressor/regressor.onnx"] == "regressor"
    (farm.workdir / "regressor.onnx").write_bytes(store.get_bytes(regressor_key(job_id, "regressor.onnx")))
    exported = OnnxLocalizer(farm.workdir / "regressor.onnx").metadata
    assert exported.scene_id == pipeline_job["scene_id"] and exported.metrics["frames"] == TEST_FRAMES
    assert exported.metrics["median_translation_m"] == pytest.approx(metrics["median_translation_m"])
    assert artifacts["checkpoint/model.safetensors"] == "checkpoint" and artifacts["manifest.json"] == "manifest"
    # One density query per checkpoint (issue #20): nerf_train stored the grid beside the weights (the render workers
    # install it as their occupancy when they load the checkpoint); the poses stage says where its density came from.
    assert artifacts["checkpoint/density_grid.safetensors"] == "checkpoint"
    source = json.loads(store.get_bytes(f"jobs/{job_id}/lens/summary.json"))["density_source"]
    assert source == "density_grid" or source.startswith("network (the checkpoint's density grid has cells of")

    # Both gpu workers (compose services gpu-worker-0 and gpu-worker-1, named by their --name) rendered: 16 views in
    # 4 chunks, each finished on its first attempt.
    database = farm.database()
    try:
        with database.session() as session:
            chunks = session.scalars(select(RenderChunk).where(RenderChunk.job_id == job_id)).all()
            rows = [(chunk.state, chunk.attempts, chunk.worker.split("@")[0]) for chunk in chunks]
    finally:
        database.dispose()
    assert len(rows) == VIRTUAL_VIEWS // CHUNK_SIZE
    assert {(state, attempts) for state, attempts, _ in rows} == {("succeeded", 1)}
    assert {worker for _, _, worker in rows} == {"gpu-worker-0", "gpu-worker-1"}, rows
    print(f"pipeline wall time {pipeline_job['wall_s']:.1f} s; chunks by worker {sorted(w for *_, w in rows)}")


def test_active_placement_pipeline_places_in_rounds_and_renders_what_it_chose(farm, scene_id):
    # The same micro pipeline with placement "active" (issue #20): 2 rounds of 8 views from a pool of 2 x 16 = 32;
    # round 1's scorer, 2 steps of the job's MobileNet CoordiNet, scores the 32 - 8 = 24 free candidates.
    body = pipeline_body(scene_id)
    body["poses"] |= {"placement": "active", "active": {"rounds": 2, "pool_factor": 2.0, "scorer_steps": 2}}
    job = farm.wait_job(farm.submit(body), PIPELINE_TIMEOUT_S)
    assert job["state"] == "succeeded", f"{job}\n{farm.logs()}"
    store = farm.store()
    summary = json.loads(store.get_bytes(f"jobs/{job['id']}/lens/summary.json"))
    assert (summary["placement"], summary["round_sizes"], summary["pool_size"]) == ("active", [8, 8], 32)
    assert [(r["candidates"], r["steps"]) for r in summary["score_rounds"]] == [(24, 2)]
    planned = json.loads(store.get_bytes(f"jobs/{job['id']}/poses.json"))["frames"]
    assert len(planned) == VIRTUAL_VIEWS
    assert sorted(farm.keys(f"jobs/{job['id']}/views/")) == [view_key(job["id"], i) for i in range(VIRTUAL_VIEWS)]
    metrics = json.loads(store.get_bytes(f"jobs/{job['id']}/metrics.json"))
    assert metrics["synthetic_frames"] == VIRTUAL_VIEWS


def test_cancelled_render_stops_within_one_view_and_keeps_its_views(farm, pipeline_job):
    # 24 views at 64x48 (about 0.5 s each on these cores) in 2 chunks of 12, one per gpu worker: the 16 virtual
    # poses of the pipeline, then the first 8 again.
    planned = json.loads(farm.store().get_bytes(f"jobs/{pipeline_job['id']}/poses.json"))["frames"]
    poses = [frame["c2w"] for frame in (planned * 2)[:24]]
    job_id = farm.submit({"kind": "render", "checkpoint": {"job_id": pipeline_job["id"]}, "poses": poses,
                          "resolution": {"width": 64, "height": 48}, "chunk_size": 12})
    deadline = time.monotonic() + 90
    while farm.job(job_id)["progress"]["done"] < 3:
        assert time.monotonic() < deadline, f"{farm.job(job_id)}\n{farm.logs()}"
        time.sleep(0.05)
    cancelled = farm.http.post(f"/v1/jobs/{job_id}/cancel")
    assert cancelled.status_code == 200 and cancelled.json()["state"] == "cancelled"
    at_cancel = set(farm.keys(f"jobs/{job_id}/views/"))  # every view stored once the flag was up

    database = farm.database()
    try:
        deadline = time.monotonic() + 30
        while True:  # wait for the running chunks to see the flag, and for the queued ones to be taken and dropped
            with database.session() as session:
                chunks = session.scalars(select(RenderChunk).where(RenderChunk.job_id == job_id)).all()
                states = {chunk.index: (chunk.state, chunk.first_pose, chunk.pose_count) for chunk in chunks}
            if all(state not in ("running", "queued") for state, _, _ in states.values()):
                break
            assert time.monotonic() < deadline, states
            time.sleep(0.1)
    finally:
        database.dispose()
    time.sleep(0.5)
    final = set(farm.keys(f"jobs/{job_id}/views/"))
    job = farm.job(job_id)
    assert job["state"] == "cancelled" and all(stage["state"] == "cancelled" for stage in job["stages"])
    assert {state for state, _, _ in states.values()} == {"cancelled"}
    # Views finished before the cancel are kept; each chunk rendered at most the one view it was on.
    assert at_cancel <= final and len(final) < 24
    for _, first, count in states.values():
        in_chunk = {view_key(job_id, i) for i in range(first, first + count)}
        assert len(final & in_chunk) - len(at_cancel & in_chunk) <= 1
        # Views land in order: what a chunk kept is a prefix of its poses.
        assert final & in_chunk == {view_key(job_id, i) for i in range(first, first + len(final & in_chunk))}
    # The progress counted exactly the views stored.
    assert job["progress"]["done"] == len(final)
    listed = {item["key"] for item in farm.http.get(f"/v1/jobs/{job_id}/artifacts").json()["items"]}
    assert final <= listed
