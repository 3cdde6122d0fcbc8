"""`lens_client` against the real API (uvicorn) and a real worker: every route, typed answers, typed errors,
waiting helpers, pagination, and models that match the server's OpenAPI schema."""

from __future__ import annotations

import json
import shutil
import sys
import zipfile

import httpx
import pytest

import lens_client
from lens_client import (
    Conflict,
    InvalidRequest,
    JobFailed,
    JobState,
    LensClient,
    NotFound,
    RetryPolicy,
    TransportError,
    Unauthorized,
    WaitTimeout,
)
from lens_client.models import Artifact, Job, JobSummary, Scene

pytestmark = pytest.mark.slow


def test_the_client_imports_neither_torch_nor_the_server(farm):
    import subprocess

    code = ("import sys, lens_client, lens_client.client; "
            "bad = [m for m in ('torch', 'fastapi', 'sqlalchemy', 'services', 'celery') if m in sys.modules]; "
            "print(bad)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_health_and_readiness(farm):
    with farm.client() as client:
        assert client.health().status == "ok"
        ready = client.ready()
    assert ready.ready and set(ready.checks) == {"database", "broker", "storage"}
    assert all(check.ok for check in ready.checks.values())


def test_client_models_match_the_servers_openapi_schema(farm):
    spec = httpx.get(f"{farm.url}/openapi.json").json()["components"]["schemas"]
    pairs = {
        "ScenePublic": lens_client.Scene, "SceneList": lens_client.SceneList, "JobPublic": Job,
        "JobSummary": JobSummary, "JobList": lens_client.JobList, "ArtifactPublic": Artifact,
        "ArtifactList": lens_client.ArtifactList, "StagePublic": lens_client.Stage, "Readiness": lens_client.Readiness,
        "LocalizeResult": lens_client.Localization, "LocalizedImage": lens_client.LocalizedImage,
        "RegressorModel": lens_client.RegressorModel,
    }
    for server_name, model in pairs.items():
        schema = spec[server_name]
        server_fields, required = set(schema["properties"]), set(schema.get("required", []))
        client_fields = set(model.model_fields)
        assert client_fields <= server_fields, (server_name, client_fields - server_fields)
        assert required <= client_fields, (server_name, required - client_fields)
    # The enums are the server's, value for value.
    assert spec["JobState"]["enum"] == [state.value for state in JobState]
    assert spec["JobKind"]["enum"] == [kind.value for kind in lens_client.JobKind]
    assert spec["ArtifactKind"]["enum"] == [kind.value for kind in lens_client.ArtifactKind]


def test_scene_upload_list_get_register_and_delete(farm, scene_id, tmp_path):
    with farm.client() as client:
        scene = client.get_scene(scene_id)
        assert isinstance(scene, Scene) and scene.name == "micro-toyworld" and scene.format == "nerfstudio"
        # 8 train + 4 test frames (minifarm.py); the toy world's cameras walk at 1.6 m on z = 0.
        assert scene.frames == 12 and scene.split_sizes == {"train": 8, "test": 4}
        assert scene.bounds.min[2] == pytest.approx(1.6) and scene.metric_scale == 1.0
        assert scene_id in [s.id for s in client.list_scenes(limit=200).items]
        assert scene_id in [s.id for s in client.iter_scenes(validation="valid", page=1)]

        # The same scene registered from an archive already in the store (a file:// URI), then deleted.
        source = farm.storage / "incoming" / "copy.zip"
        source.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(farm.storage / scene.archive.key, source)
        copy = client.create_scene(source.as_uri(), name="copy")
        assert copy.source_uri == source.as_uri() and copy.name == "copy"
        assert client.wait_for_scene(copy.id, timeout=30, poll=0.1).validation.status == "valid"
        client.delete_scene(copy.id)
        with pytest.raises(NotFound) as missing:
            client.get_scene(copy.id)
    assert missing.value.status == 404 and missing.value.code == "not_found"
    assert copy.id in missing.value.message


def test_a_bad_archive_is_a_typed_error_naming_the_field(farm, tmp_path):
    bad = tmp_path / "notes.zip"
    with zipfile.ZipFile(bad, "w") as archive:
        archive.writestr("notes.txt", "no scene in here")
    with farm.client() as client, pytest.raises(InvalidRequest) as error:
        client.upload_scene(bad)
    assert error.value.status == 422 and error.value.field == "archive"
    assert json.loads(error.value.body)["error"]["code"] == error.value.code


def test_job_body_errors_carry_the_apis_validation_detail(farm, scene_id):
    with farm.client() as client:
        with pytest.raises(InvalidRequest) as error:
            client.create_job({"kind": "nerf_train", "scene_id": scene_id, "steps": 0})
        assert error.value.field == "steps" and error.value.code == "validation_error"
        assert error.value.detail[0].loc == ["body", "steps"]
        with pytest.raises(InvalidRequest) as missing:
            client.create_job({"kind": "nerf_train", "scene_id": "no-such-scene"})
        assert missing.value.field == "scene_id" and "no scene with id 'no-such-scene'" in missing.value.message


def test_unauthorized_and_unreachable(farm):
    with LensClient(farm.url, "lens_not-a-key") as client, pytest.raises(Unauthorized) as error:
        client.list_jobs()
    assert error.value.code == "unauthorized" and "invalid or revoked" in error.value.message
    with LensClient(farm.url, None) as client:
        assert client.health().status == "ok"  # the probes need no key
        with pytest.raises(Unauthorized):
            client.get_job("anything")
    from farm_servers import free_port

    policy = RetryPolicy(attempts=3, backoff_s=0.01, jitter=0)
    with LensClient(f"http://127.0.0.1:{free_port()}", "k", retry=policy) as client, \
            pytest.raises(TransportError) as down:
        client.health()
    assert isinstance(down.value.cause, httpx.ConnectError)


def test_jobs_submit_idempotently_list_wait_and_cancel(idle):
    # On the API with no worker, so the job stays queued until it is cancelled.
    body = {"kind": "nerf_train", "scene_id": idle.scene_id, "preset": "small", "steps": 3}
    with idle.client() as client:
        job = client.create_job(body, idempotency_key="client-test-nerf")
        again = client.create_job(body, idempotency_key="client-test-nerf")
        assert again.id == job.id and job.kind == "nerf_train" and job.state == "queued"
        assert job.request["steps"] == 3 and [stage.name for stage in job.stages] == ["nerf_train"]
        assert job.id in [j.id for j in client.list_jobs(kind="nerf_train", state="queued", limit=200).items]
        assert client.list_jobs(kind="pipeline").total == 0
        with pytest.raises(WaitTimeout) as waited:
            client.wait_for_job(job.id, timeout=0.2, poll=0.1)
        assert waited.value.last.id == job.id and waited.value.last.state == "queued"
        cancelled = client.cancel_job(job.id)
        assert cancelled.state == "cancelled" and cancelled.timings.finished_at is not None
        with pytest.raises(Conflict) as conflict:
            client.cancel_job(job.id)
        assert conflict.value.code == "job_finished"
        seen = []
        with pytest.raises(JobFailed) as failed:
            client.wait_for_job(job.id, timeout=10, poll=0.1, on_update=seen.append, raise_on_failure=True)
    assert failed.value.job.state == "cancelled" and [j.state for j in seen] == ["cancelled"]


def test_wait_for_job_reports_every_poll_until_success(farm, pipeline_job):
    seen = []
    with farm.client() as client:
        job = client.wait_for_job(pipeline_job.id, timeout=5, poll=0.1, on_update=seen.append)
    assert job.state == "succeeded" and job.finished and seen == [job]
    assert [stage.name for stage in job.stages] == ["nerf_train", "poses", "render", "train_regressor"]
    assert all(stage.state == "succeeded" for stage in job.stages)
    render = job.stages[2]
    assert render.progress.done == render.progress.total == 8  # minifarm.VIRTUAL_VIEWS


def test_artifacts_page_by_page_and_read(farm, pipeline_job):
    with farm.client() as client:
        everything = client.list_artifacts(pipeline_job.id, limit=1000)
        paged = list(client.iter_artifacts(pipeline_job.id, page=5))
        metrics = json.loads(client.read_artifact(next(a for a in paged if a.name == "metrics.json")))
    assert everything.next_after is None and [a.key for a in paged] == [a.key for a in everything.items]
    names = {a.name: a.kind.value for a in paged}
    assert names["plots/top_down.png"] == "plot" and names["plots/contact_sheet.png"] == "plot"
    assert names["plots/error_cdf.png"] == "plot" and names["views/000007.png"] == "view"
    assert metrics["frames"] == 4 and metrics["synthetic_frames"] == 8 and metrics["real_frames"] == 8
    with farm.client() as client, pytest.raises(NotFound):
        client.list_artifacts("no-such-job")
