"""Cancelling a running `nerf_train` or `poses` job frees its worker within seconds: training asks the job store
whether the job was cancelled before its next step, the poses stage before every chunk of density queries (at most
every LENS_CANCEL_CHECK_INTERVAL_S, 1 s); the stage stops and the worker takes the render work that waited behind
it; the same holds for a cancel during the camera placement (asked before every candidate grid). Real processes:
Redis, PostgreSQL, moto, uvicorn, workers."""

from __future__ import annotations

import time

import pytest
from farm_harness import Farm, scene_archive

pytestmark = pytest.mark.slow

FREE_WITHIN_S = 10.0
"""The issue's bound: from the cancel to the next task running on the worker."""


def toy_scene_archive(folder) -> bytes:
    """A zip of the outdoor toy world (4 training frames and 1 test frame of 16 x 12 pixels) written to `folder`."""
    from lens_core.datasets.toyworld import make_scene, write_scene

    write_scene(make_scene("outdoor", n_train=4, n_test=1, width=16, height=12), folder, progress=False)
    return scene_archive(folder)


def wait_for(condition, timeout_s: float, what: str, farm: Farm):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"{what} not within {timeout_s} s\n{farm.logs()}")


@pytest.fixture(scope="module")
def toy_scene_id(fault_farm_session, tmp_path_factory) -> str:
    farm = fault_farm_session
    archive = toy_scene_archive(tmp_path_factory.mktemp("toyworld"))
    response = farm.http.post("/v1/scenes", files={"archive": ("toy.zip", archive, "application/zip")})
    assert response.status_code == 201, response.text
    scene_id = response.json()["id"]

    def validated() -> dict | None:
        scene = farm.http.get(f"/v1/scenes/{scene_id}").json()
        return None if scene["validation"]["status"] == "pending" else scene

    scene = wait_for(validated, 60, "scene validation", farm)
    assert scene["validation"]["status"] == "valid", scene
    return scene_id


def test_cancelling_a_running_nerf_train_frees_the_worker(farm, toy_scene_id):
    farm.gpu[1].stop()  # one gpu worker: the render can only run once the training stopped (restarted afterwards)
    worker = farm.gpu[0]
    # 300,000 steps of the fast preset (LENS_MAX_NERF_STEPS): hours on a CPU, unless the cancel stops it.
    nerf_id = farm.submit({"kind": "nerf_train", "scene_id": toy_scene_id, "preset": "fast", "steps": 300_000})
    wait_for(lambda: farm.job(nerf_id)["state"] == "running", 60, "nerf_train running", farm)
    log_start = worker.log.stat().st_size
    render_id = farm.submit(farm.render_body(views=4, chunk_size=4))
    # The render's chunk is planned (cpu worker) and waits on the gpu queue behind the training.
    wait_for(lambda: farm.chunks(render_id), 30, "render chunk planned", farm)
    time.sleep(2.0)
    assert [chunk.state for chunk in farm.chunks(render_id)] == ["queued"], farm.logs()
    assert farm.job(nerf_id)["state"] == "running"

    cancelled_at = time.monotonic()
    response = farm.http.post(f"/v1/jobs/{nerf_id}/cancel")
    assert response.status_code == 200, response.text
    wait_for(lambda: farm.chunks(render_id)[0].state != "queued", FREE_WITHIN_S,
             "the render chunk claimed after the cancel", farm)
    freed_s = time.monotonic() - cancelled_at
    print(f"worker free {freed_s:.2f} s after the cancel")
    assert freed_s < FREE_WITHIN_S
    assert farm.chunks(render_id)[0].worker is not None and worker.owns(farm.chunks(render_id)[0].worker)

    assert farm.wait_job(render_id, 60)["state"] == "succeeded"
    nerf = farm.job(nerf_id)
    assert nerf["state"] == "cancelled" and nerf["stages"][0]["state"] == "cancelled"
    log = worker.log.read_text(errors="replace")[log_start:]
    # The training itself stopped (before its next step), the task ended as cancelled; nothing was stored.
    assert f"job {nerf_id} nerf_train: stopped at step" in log, log[-3000:]
    assert f"job {nerf_id} nerf_train: stopped: the job was cancelled" in log, log[-3000:]
    assert farm.keys(f"jobs/{nerf_id}/checkpoint/") == []


def cancel_frees_the_cpu_worker(farm, poses_id: str, render_id: str) -> None:
    """Cancel the running poses job: the render queued behind it on the cpu queue is planned within
    FREE_WITHIN_S and succeeds, and the poses job ends cancelled."""
    cancelled_at = time.monotonic()
    response = farm.http.post(f"/v1/jobs/{poses_id}/cancel")
    assert response.status_code == 200, response.text
    wait_for(lambda: farm.chunks(render_id), FREE_WITHIN_S, "the render planned after the cancel", farm)
    freed_s = time.monotonic() - cancelled_at
    print(f"worker free {freed_s:.2f} s after the cancel")
    assert freed_s < FREE_WITHIN_S
    assert farm.wait_job(render_id, 60)["state"] == "succeeded"
    assert farm.job(poses_id)["state"] == "cancelled"


def test_cancelling_a_running_poses_job_frees_the_worker(farm, toy_scene_id):
    worker = farm.cpu  # the one cpu worker: poses and plan_render share it
    nerf_id = farm.submit({"kind": "nerf_train", "scene_id": toy_scene_id, "preset": "fast", "steps": 2})
    assert farm.wait_job(nerf_id, 120)["state"] == "succeeded"
    # r_v = 64 along the smallest edge of B+ (2 m: the toy cameras' flat box grown by E_max = 1 m; B+ is about
    # 27 x 19 x 2 m): about 867 x 615 x 64 = 34 million cells, 131 chunks of 262,144 density queries, minutes on
    # one CPU thread.
    parameters = {"grid": "2d", "r_v": 64, "t_sigma": 20.0, "d_max_m": 8.0, "d_sigma_m": 1.0, "e_max_m": 1.0,
                  "theta_deg": 15.0}
    poses_id = farm.submit({"kind": "poses", "checkpoint": {"job_id": nerf_id}, "parameters": parameters, "n": 5})
    wait_for(lambda: farm.job(poses_id)["state"] == "running", 60, "poses running", farm)
    log_start = worker.log.stat().st_size
    render_id = farm.submit(farm.render_body(views=4, chunk_size=4))
    time.sleep(3.0)
    # The render's plan_render waits on the cpu queue behind the poses stage: no chunk is planned yet.
    assert farm.chunks(render_id) == [] and farm.job(poses_id)["state"] == "running", farm.logs()

    cancel_frees_the_cpu_worker(farm, poses_id, render_id)
    log = worker.log.read_text(errors="replace")[log_start:]
    assert f"job {poses_id} poses: stopped during the density volume (chunk" in log, log[-3000:]
    assert f"job {poses_id} poses: stopped: the job was cancelled" in log, log[-3000:]
    assert farm.keys(f"jobs/{poses_id}/") == []


def test_cancelling_a_poses_job_during_the_camera_placement_frees_the_worker(farm, toy_scene_id):
    worker = farm.cpu
    nerf_id = farm.submit({"kind": "nerf_train", "scene_id": toy_scene_id, "preset": "fast", "steps": 2})
    assert farm.wait_job(nerf_id, 120)["state"] == "succeeded"
    # E_max = 10 m makes B+ about 47 x 39 x 20 m (the toy cameras' flat box grown by 10 m on each side), so r_v = 8
    # gives a density volume of about 19 x 16 x 8 = 2,400 cells (milliseconds). Then a 3d grid of candidate cameras,
    # refined r_i = 1, 2, ... while fewer than n = 100 survive; none does, since d_max = 1 cm keeps only a candidate
    # on a training camera (4 at most). Grid i holds about (47/20 i)(39/20 i)(i) = 4.6 i^3 candidates: up to
    # i = 120 (LENS's cap of 8 million a grid), minutes of KD-tree queries, checked for a cancel before each grid
    # (grid 50, 575,000 candidates, takes about a second).
    parameters = {"grid": "3d", "r_v": 8, "t_sigma": 20.0, "d_max_m": 0.01, "d_sigma_m": 1.0, "e_max_m": 10.0,
                  "theta_deg": 15.0}
    poses_id = farm.submit({"kind": "poses", "checkpoint": {"job_id": nerf_id}, "parameters": parameters, "n": 100})
    wait_for(lambda: farm.job(poses_id)["state"] == "running", 60, "poses running", farm)
    log_start = worker.log.stat().st_size
    render_id = farm.submit(farm.render_body(views=4, chunk_size=4))
    time.sleep(4.0)  # the volume is done (milliseconds); the cameras are being placed (grid 60 or so here)
    assert farm.chunks(render_id) == [] and farm.job(poses_id)["state"] == "running", farm.logs()

    cancel_frees_the_cpu_worker(farm, poses_id, render_id)
    log = worker.log.read_text(errors="replace")[log_start:]
    assert f"job {poses_id} poses: stopped during the virtual camera placement (grid" in log, log[-3000:]
    assert f"job {poses_id} poses: stopped: the job was cancelled" in log, log[-3000:]
    assert farm.keys(f"jobs/{poses_id}/") == []
