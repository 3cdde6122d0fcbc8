"""No job runs on a scene that is not valid, on the fault farm's real processes: a job posted while its scene's
validation is still pending is accepted and waits; once the validation ends `invalid` (the reason naming the
member, never a worker path) the job fails `scene_invalid` without having started, and a new job on that scene is
refused with 409."""

from __future__ import annotations

import io
import sys
import zipfile
from pathlib import Path

import pytest
from test_cancel_stages import wait_for

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "workers"))

from test_workers_scenes import tiny_npz  # noqa: E402

pytestmark = pytest.mark.slow


def test_a_job_waits_for_its_scene_and_never_runs_on_an_invalid_one(farm):
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("lego.npz", tiny_npz(nan_pose=True))  # the API's header checks pass; the reader refuses
    farm.cpu.stop()  # nobody validates yet: the scene stays pending while the job is posted
    response = farm.http.post("/v1/scenes", files={"archive": ("lego.zip", buffer.getvalue(), "application/zip")})
    assert response.status_code == 201, response.text
    scene_id = response.json()["id"]
    assert response.json()["validation"]["status"] == "pending"
    body = {"kind": "nerf_train", "scene_id": scene_id, "preset": "fast", "steps": 2}
    job_id = farm.submit(body)

    farm.cpu.start()
    farm.cpu.wait_ready()
    job = farm.wait_job(job_id, 90)
    assert (job["state"], job["error"]["reason"]) == ("failed", "scene_invalid"), job
    assert job["timings"]["started_at"] is None and job["attempts"] == 0  # it never ran
    scene = farm.http.get(f"/v1/scenes/{scene_id}").json()
    assert scene["validation"]["status"] == "invalid"
    assert scene["validation"]["error"] == "lego.npz: poses[0]: NaN or infinite value in pose", scene
    assert scene_id in job["error"]["message"] and "worker-cache" not in job["error"]["message"]

    refused = farm.http.post("/v1/jobs", json=body)
    assert refused.status_code == 409, refused.text
    assert refused.json()["error"]["code"] == "scene_invalid"
    wait_for(lambda: farm.http.delete(f"/v1/scenes/{scene_id}").status_code == 204, 10, "scene deleted", farm)
