"""POST/GET /v1/jobs and cancel through a real uvicorn process; dispatch checked on the real Redis broker."""

from __future__ import annotations

import base64
import json
import uuid

import pytest
from farm_servers import TEST_OWNER
from scene_archives import seven_scenes_files, zip_bytes
from sqlalchemy import select

from services.contracts import JobState
from services.db import Database, DispatchRecord, Job, Scene

IDENTITY = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
UNIT_POSE = {"position": [0.0, 1.0, 2.0], "quaternion": [1.0, 0.0, 0.0, 0.0]}
RESOLUTION = {"width": 160, "height": 120}


@pytest.fixture(scope="module")
def scene_ids(api, shared_data) -> dict:
    """One uploaded scene per backend."""
    response = api.client.post(
        "/v1/scenes", files={"archive": ("kitchen.zip", zip_bytes(seven_scenes_files(shared_data)))}
    )
    assert response.status_code == 201, response.text
    return response.json()["id"]


@pytest.fixture
def scene_id(scene_ids) -> str:
    return scene_ids


def submit(api, body: dict, **headers):
    return api.client.post("/v1/jobs", json=body, headers=headers)


def nerf_job(api, scene_id: str) -> dict:
    response = submit(api, {"kind": "nerf_train", "scene_id": scene_id, "preset": "small"})
    assert response.status_code == 202, response.text
    return response.json()


def broker_messages(broker, prefix: str, queue: str) -> list[dict]:
    """Celery messages waiting in `queue` (every priority sub-queue), oldest first."""
    messages = []
    for key in sorted(broker.scan_iter(match=f"{prefix}{queue}*")):
        name = key.decode()[len(prefix) :]
        if name != queue and not name.startswith(f"{queue}:"):
            continue
        messages += [json.loads(raw) for raw in reversed(broker.lrange(key, 0, -1))]
    return messages


def decoded_body(message: dict) -> list:
    return json.loads(base64.b64decode(message["body"]))


def test_nerf_train_job_is_accepted_and_dispatched(api, scene_id, broker):
    response = submit(api, {"kind": "nerf_train", "scene_id": scene_id, "priority": 9})
    assert response.status_code == 202, response.text
    job = response.json()
    assert response.headers["location"] == f"/v1/jobs/{job['id']}"
    assert (job["kind"], job["state"], job["scene_id"], job["priority"]) == ("nerf_train", "queued", scene_id, 9)
    assert [stage["name"] for stage in job["stages"]] == ["nerf_train"]
    assert job["request"]["preset"] == "paper"  # the default is filled in and stored
    messages = broker_messages(broker, api.server.broker_key_prefix, "gpu")
    assert len(messages) == 1
    headers = messages[0]["headers"]
    assert (headers["task"], headers["id"]) == ("lens.nerf_train", job["id"])
    args, kwargs, _ = decoded_body(messages[0])
    assert (args, kwargs) == ([], {"job_id": job["id"]})  # ids only
    # Priority 9 (most urgent) maps to Redis priority 0, which kombu keeps in the bare queue name.
    assert messages[0]["properties"]["priority"] == 0


def test_low_priority_goes_to_a_lower_priority_subqueue(api, scene_id, broker):
    job = submit(api, {"kind": "nerf_train", "scene_id": scene_id, "priority": 2}).json()
    prefix = api.server.broker_key_prefix
    # Job priority 2 -> Redis priority 9 - 2 = 7 -> kombu sub-queue "gpu:7".
    assert broker.llen(f"{prefix}gpu:7") == 1
    message = json.loads(broker.lindex(f"{prefix}gpu:7", 0))
    assert message["headers"]["id"] == job["id"]


def test_every_kind_is_accepted(api, scene_id, broker):
    checkpoint = nerf_job(api, scene_id)
    poses = submit(
        api, {"kind": "poses", "checkpoint": {"job_id": checkpoint["id"]}, "preset": "indoor", "ratio": 10}
    ).json()
    render_explicit = submit(
        api,
        {
            "kind": "render",
            "checkpoint": {"job_id": checkpoint["id"]},
            "poses": [IDENTITY, UNIT_POSE],
            "resolution": RESOLUTION,
            "appearance": {"mode": "fixed", "embedding": 0},
            "chunk_size": 8,
        },
    ).json()
    render_from_poses = submit(
        api,
        {
            "kind": "render",
            "checkpoint": {"job_id": checkpoint["id"]},
            "poses_job_id": poses["id"],
            "resolution": RESOLUTION,
        },
    ).json()
    regressor = submit(
        api,
        {
            "kind": "train_regressor",
            "scene_id": scene_id,
            "synthetic": [{"job_id": render_explicit["id"]}],
            "backbone": "mobilenet_v3_small",
            "epochs": 2,
        },
    ).json()
    pipeline = submit(
        api,
        {
            "kind": "pipeline",
            "scene_id": scene_id,
            "poses": {"preset": "indoor", "n": 50},
            "render": {"resolution": RESOLUTION},
            "regressor": {"epochs": 3},
        },
    ).json()
    assert poses["state"] == "queued" and poses["depends_on"] == [checkpoint["id"]]
    assert poses["scene_id"] == scene_id  # inherited from the checkpoint's job
    assert render_explicit["progress"] == {"done": 0, "total": 2, "fraction": 0.0}
    assert render_from_poses["depends_on"] == [checkpoint["id"], poses["id"]]
    assert regressor["depends_on"] == [render_explicit["id"]]
    assert [s["name"] for s in pipeline["stages"]] == ["nerf_train", "poses", "render", "train_regressor"]
    prefix = api.server.broker_key_prefix
    tasks = {
        m["headers"]["id"]: (queue, m["headers"]["task"])
        for queue in ("gpu", "cpu", "train")
        for m in broker_messages(broker, prefix, queue)
    }
    assert tasks[poses["id"]] == ("cpu", "lens.poses")
    assert tasks[render_explicit["id"]] == ("cpu", "lens.plan_render")
    assert tasks[render_from_poses["id"]] == ("cpu", "lens.plan_render")
    assert tasks[regressor["id"]] == ("train", "lens.train_regressor")
    assert tasks[pipeline["id"]] == ("cpu", "lens.pipeline")


def test_idempotency_key(api, scene_id, broker):
    key = str(uuid.uuid4())
    body = {"kind": "nerf_train", "scene_id": scene_id}
    first = submit(api, body, **{"Idempotency-Key": key})
    # The same body with its default written out and keys reordered is the same request.
    again = submit(api, {"preset": "vanilla", **body}, **{"Idempotency-Key": key})
    assert first.status_code == again.status_code == 202
    assert again.json()["id"] == first.json()["id"]
    assert again.headers["location"] == first.headers["location"]
    assert again.headers["idempotent-replayed"] == "true"
    assert len(broker_messages(broker, api.server.broker_key_prefix, "gpu")) == 1  # sent once
    other = submit(api, {**body, "preset": "small"}, **{"Idempotency-Key": key})
    assert other.status_code == 422
    assert other.json()["detail"][0]["loc"] == ["header", "Idempotency-Key"]
    fresh = submit(api, body, **{"Idempotency-Key": str(uuid.uuid4())})
    assert fresh.json()["id"] != first.json()["id"]


def test_nerf_presets_are_the_cores_and_the_old_names_still_work(api, scene_id):
    # `paper` and `fast` are lens_core.nerf.config's presets; `vanilla` and `small` were the farm's names for them
    # and are stored under the current name, so an old client's body is the same request as a new one's.
    stored = {}
    for preset in ("paper", "fast", "vanilla", "small"):
        response = submit(api, {"kind": "nerf_train", "scene_id": scene_id, "preset": preset})
        assert response.status_code == 202, response.text
        stored[preset] = response.json()["request"]["preset"]
    assert stored == {"paper": "paper", "fast": "fast", "vanilla": "paper", "small": "fast"}
    key = str(uuid.uuid4())
    new = submit(api, {"kind": "nerf_train", "scene_id": scene_id, "preset": "fast"}, **{"Idempotency-Key": key})
    old = submit(api, {"kind": "nerf_train", "scene_id": scene_id, "preset": "small"}, **{"Idempotency-Key": key})
    assert old.json()["id"] == new.json()["id"] and old.headers["idempotent-replayed"] == "true"
    refused = submit(api, {"kind": "nerf_train", "scene_id": scene_id, "preset": "huge"})
    assert refused.status_code == 422
    assert refused.json()["detail"][0]["loc"] == ["body", "preset"]


def test_idempotency_key_is_per_api_key(api, scene_id):
    key = str(uuid.uuid4())
    body = {"kind": "nerf_train", "scene_id": scene_id}
    mine = submit(api, body, **{"Idempotency-Key": key}).json()
    other_client_key = api.server.create_key("other", owner=TEST_OWNER)  # same owner, so the scene is found
    theirs = api.client.post(
        "/v1/jobs", json=body, headers={"Idempotency-Key": key, "Authorization": f"Bearer {other_client_key}"}
    ).json()
    assert theirs["id"] != mine["id"]


def _render(poses, **extra) -> dict:
    return {"kind": "render", "checkpoint": {"uri": "s3://x/y"}, "poses": poses, "resolution": RESOLUTION, **extra}


@pytest.mark.parametrize(
    "body, loc, error_type",
    [
        (
            _render([IDENTITY, IDENTITY, IDENTITY, {"position": [0, 0, 0], "quaternion": [1, 0, 0, 0.1]}]),
            ["body", "poses", 3, "quaternion"],
            "value_error",
        ),
        (
            _render([{"position": [0, 0, 0], "quaternion": [0, 0, 0, 0]}]),
            ["body", "poses", 0, "quaternion"],
            "value_error",
        ),
        (_render([]), ["body", "poses"], "too_short"),
        (_render([[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]]), ["body", "poses", 0, "matrix"], "value_error"),
        (
            _render([[[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]]),
            ["body", "poses", 0, "matrix"],
            "value_error",
        ),
        (_render([{"position": [0, 0, 0]}]), ["body", "poses", 0, "quaternion"], "value_error"),
        (_render([IDENTITY], chunk_size=0), ["body", "chunk_size"], "greater_than_equal"),
        (_render([IDENTITY], poses_job_id="abc"), ["body", "poses_job_id"], "value_error"),
        (_render([IDENTITY], appearance={"mode": "fixed"}), ["body", "appearance", "embedding"], "value_error"),
        ({"kind": "poses", "checkpoint": {"uri": "s3://x/y"}, "preset": "indoor"}, ["body", "ratio"], "value_error"),
        ({"kind": "poses", "checkpoint": {"uri": "s3://x/y"}, "n": 5}, ["body", "parameters"], "value_error"),
        (
            {"kind": "poses", "checkpoint": {}, "n": 5, "preset": "outdoor"},
            ["body", "checkpoint", "uri"],
            "value_error",
        ),
        ({"kind": "nerf_train", "scene_id": "s", "priority": 10}, ["body", "priority"], "less_than_equal"),
        ({"kind": "nerf_train", "scene_id": "s", "preset": "huge"}, ["body", "preset"], "literal_error"),
        ({"kind": "nerf_train", "scene_id": "s", "colour": "red"}, ["body", "colour"], "extra_forbidden"),
        ({"kind": "paint", "scene_id": "s"}, ["body"], "union_tag_invalid"),
        ({"kind": "train_regressor", "scene_id": "s"}, ["body", "epochs"], "missing"),
        # Active placement trains CoordiNet on renders: only a pipeline job has the render size and regressor.
        ({"kind": "poses", "checkpoint": {"uri": "s3://x/y"}, "preset": "indoor", "n": 5, "placement": "active"},
         ["body", "placement"], "value_error"),
        ({"kind": "pipeline", "scene_id": "s", "poses": {"preset": "indoor", "n": 5, "placement": "active",
                                                         "active": {"rounds": 0}},
          "render": {"resolution": RESOLUTION}, "regressor": {"epochs": 1}},
         ["body", "poses", "active", "rounds"], "greater_than_equal"),
        ({"kind": "pipeline", "scene_id": "s", "poses": {"preset": "indoor", "n": 5, "placement": "greedy"},
          "render": {"resolution": RESOLUTION}, "regressor": {"epochs": 1}},
         ["body", "poses", "placement"], "literal_error"),
        # A streaming trainer takes the chunks of its own pipeline's render stage: a train_regressor job has none.
        ({"kind": "train_regressor", "scene_id": "s", "epochs": 1, "mode": "streaming"}, ["body", "mode"],
         "value_error"),
        ({"kind": "pipeline", "scene_id": "s", "poses": {"preset": "indoor", "n": 5},
          "render": {"resolution": RESOLUTION}, "regressor": {"epochs": 1, "mode": "streaming", "final_share": 0}},
         ["body", "regressor", "final_share"], "greater_than"),
    ],
)
def test_bad_bodies_are_422_naming_the_field(sqlite_api, body, loc, error_type):
    response = submit(sqlite_api, body)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert [issue["loc"] for issue in detail][0] == loc
    assert detail[0]["type"] == error_type


POSE_PARAMETERS = {"grid": "3d", "d_max_m": 0.5, "d_sigma_m": 0.2, "e_max_m": 0.2, "theta_deg": 20}


@pytest.mark.parametrize(
    "body, loc, error_type",
    [
        ({"kind": "nerf_train", "steps": "10"}, ["body", "steps"], "int_type"),
        ({"kind": "nerf_train", "steps": True}, ["body", "steps"], "int_type"),
        ({"kind": "nerf_train", "steps": 10.0}, ["body", "steps"], "int_type"),
        ({"kind": "nerf_train", "priority": "3"}, ["body", "priority"], "int_type"),
        ({"kind": "train_regressor", "epochs": True}, ["body", "epochs"], "int_type"),
        ({"kind": "train_regressor", "epochs": 2, "batch_size": "8"}, ["body", "batch_size"], "int_type"),
        ({"kind": "train_regressor", "epochs": 2, "synthetic_fraction": "0.5"}, ["body", "synthetic_fraction"],
         "float_type"),
        ({"kind": "train_regressor", "epochs": 2, "synthetic_fraction": False}, ["body", "synthetic_fraction"],
         "float_type"),
        ({"kind": "pipeline", "poses": {"preset": "indoor", "ratio": True}, "render": {"resolution": RESOLUTION},
          "regressor": {"epochs": 1}}, ["body", "poses", "ratio"], "float_type"),
        ({"kind": "pipeline", "poses": {"parameters": {**POSE_PARAMETERS, "t_sigma": "20"}, "n": 5},
          "render": {"resolution": RESOLUTION}, "regressor": {"epochs": 1}},
         ["body", "poses", "parameters", "t_sigma"], "float_type"),
        ({"kind": "pipeline", "poses": {"parameters": {**POSE_PARAMETERS, "r_v": "64"}, "n": 5},
          "render": {"resolution": RESOLUTION}, "regressor": {"epochs": 1}},
         ["body", "poses", "parameters", "r_v"], "int_type"),
        ({"kind": "pipeline", "poses": {"preset": "indoor", "n": 5},
          "render": {"resolution": {"width": "160", "height": 120}}, "regressor": {"epochs": 1}},
         ["body", "render", "resolution", "width"], "int_type"),
    ],
)
def test_numbers_are_strict(api, scene_id, body, loc, error_type):
    # Before: "10" and true were taken as the integers 10 and 1, and "0.5" as a float.
    response = submit(api, {"scene_id": scene_id, **body})
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert (detail[0]["loc"], detail[0]["type"]) == (loc, error_type)
    assert response.json()["error"]["field"] == ".".join(str(part) for part in loc[1:])


def test_integers_are_still_taken_where_a_float_is_due(api, scene_id):
    body = {"kind": "pipeline", "scene_id": scene_id, "render": {"resolution": RESOLUTION},
            "poses": {"parameters": {**POSE_PARAMETERS, "t_sigma": 20}, "n": 5},
            "regressor": {"epochs": 1, "synthetic_fraction": 1}}
    response = submit(api, body)
    assert response.status_code == 202, response.text
    request = response.json()["request"]
    assert request["poses"]["parameters"]["t_sigma"] == 20.0 and request["regressor"]["synthetic_fraction"] == 1.0


def test_nan_in_a_pose_is_422_naming_the_field(sqlite_api):
    # Python's JSON reader accepts the NaN literal; the schema must refuse it and the 422 must still render.
    pose = '{"position": [0, 0, 0], "quaternion": [NaN, 0, 0, 1]}'
    identity = json.dumps(IDENTITY)
    raw = (
        f'{{"kind": "render", "checkpoint": {{"uri": "s3://x/y"}}, "resolution": {{"width": 8, "height": 8}}, '
        f'"poses": [{identity}, {pose}]}}'
    )
    response = sqlite_api.client.post("/v1/jobs", content=raw, headers={"Content-Type": "application/json"})
    assert response.status_code == 422, response.text
    assert response.json()["detail"][0]["loc"] == ["body", "poses", 1, "quaternion", 0]
    assert response.json()["detail"][0]["type"] == "finite_number"
    assert response.json()["error"]["field"] == "poses[1].quaternion[0]"


def test_infinite_matrix_entry_is_422(sqlite_api):
    matrix = json.dumps(IDENTITY).replace("0.0, 1.0]]", "Infinity, 1.0]]", 1)
    raw = (
        f'{{"kind": "render", "checkpoint": {{"uri": "s3://x/y"}}, "resolution": {{"width": 8, "height": 8}}, '
        f'"poses": [{matrix}]}}'
    )
    response = sqlite_api.client.post("/v1/jobs", content=raw, headers={"Content-Type": "application/json"})
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"][:4] == ["body", "poses", 0, "matrix"]


def test_server_limits_on_poses_and_resolution(api, scene_id):
    checkpoint = nerf_job(api, scene_id)
    ref = {"job_id": checkpoint["id"]}
    too_many = submit(api, {"kind": "render", "checkpoint": ref, "poses": [IDENTITY] * 101, "resolution": RESOLUTION})
    assert too_many.status_code == 422  # LENS_MAX_POSES is 100 in the tests
    assert too_many.json()["detail"][0]["loc"] == ["body", "poses"]
    wide = submit(
        api, {"kind": "render", "checkpoint": ref, "poses": [IDENTITY], "resolution": {"width": 1025, "height": 10}}
    )
    assert wide.status_code == 422  # LENS_MAX_RESOLUTION is 1024
    assert wide.json()["detail"][0]["loc"] == ["body", "resolution", "width"]
    pipeline = submit(
        api,
        {
            "kind": "pipeline",
            "scene_id": scene_id,
            "poses": {"preset": "indoor", "n": 101},
            "render": {"resolution": RESOLUTION},
            "regressor": {"epochs": 1},
        },
    )
    assert pipeline.json()["detail"][0]["loc"] == ["body", "poses", "n"]
    exact = submit(
        api,
        {"kind": "render", "checkpoint": ref, "poses": [IDENTITY] * 100, "resolution": {"width": 1024, "height": 1024}},
    )
    assert exact.status_code == 202


def test_compute_limits_per_job(api, scene_id):
    """LENS_MAX_NERF_STEPS 300,000, LENS_MAX_R_V 256, LENS_MAX_REGRESSOR_EPOCHS 300 (the defaults; the tests set
    none of them): one past each limit is a 422 naming the field and the limit, the limit itself is accepted."""
    pipeline = {"kind": "pipeline", "scene_id": scene_id, "poses": {"preset": "indoor", "n": 5},
                "render": {"resolution": RESOLUTION}, "regressor": {"epochs": 1}}
    parameters = {**POSE_PARAMETERS, "r_v": 257}
    checkpoint = {"job_id": nerf_job(api, scene_id)["id"]}
    cases = [
        ({"kind": "nerf_train", "scene_id": scene_id, "steps": 300_001}, ["body", "steps"],
         "300001 NeRF steps exceed the limit of 300000"),
        ({**pipeline, "nerf": {"preset": "fast", "steps": 10_000_000}}, ["body", "nerf", "steps"],
         "10000000 NeRF steps exceed the limit of 300000"),
        ({"kind": "poses", "checkpoint": checkpoint, "parameters": parameters, "n": 5}, ["body", "parameters", "r_v"],
         "r_v = 257 exceeds the limit of 256"),
        ({**pipeline, "poses": {"parameters": {**parameters, "r_v": 1024}, "n": 5}},
         ["body", "poses", "parameters", "r_v"], "r_v = 1024 exceeds the limit of 256"),
        ({"kind": "train_regressor", "scene_id": scene_id, "epochs": 301}, ["body", "epochs"],
         "301 epochs exceed the limit of 300"),
        ({**pipeline, "regressor": {"epochs": 10_000}}, ["body", "regressor", "epochs"],
         "10000 epochs exceed the limit of 300"),
    ]
    for body, loc, message in cases:
        response = submit(api, body)
        assert response.status_code == 422, (body, response.text)
        issue = response.json()["detail"][0]
        assert (issue["loc"], issue["type"]) == (loc, "less_than_equal")
        assert message in issue["msg"]
    accepted = [
        {"kind": "nerf_train", "scene_id": scene_id, "steps": 300_000},
        {"kind": "nerf_train", "scene_id": scene_id, "preset": "paper"},  # the preset's 300,000 steps
        {"kind": "poses", "checkpoint": checkpoint, "parameters": {**parameters, "r_v": 256}, "n": 5},
        {"kind": "train_regressor", "scene_id": scene_id, "epochs": 300},
        {**pipeline, "nerf": {"steps": 300_000}, "regressor": {"epochs": 300}},
    ]
    for body in accepted:
        assert submit(api, body).status_code == 202, body


def test_a_view_ratio_counts_against_the_view_limit_once_the_scene_is_counted(api, shared_data):
    scene = api.client.post("/v1/scenes", files={"archive": ("k.zip", zip_bytes(seven_scenes_files(shared_data)))})
    scene_id = scene.json()["id"]
    pipeline = {"kind": "pipeline", "scene_id": scene_id, "render": {"resolution": RESOLUTION},
                "regressor": {"epochs": 1}}
    # Not validated yet: the training frames are unknown, a ratio is taken (the schema bounds it by 1000).
    assert submit(api, {**pipeline, "poses": {"preset": "indoor", "ratio": 1000}}).status_code == 202
    db = Database(api.server.database_url)
    with db.session() as session:
        row = session.get(Scene, scene_id)
        row.validation_status, row.frames, row.split_sizes = "valid", 15, {"train": 12, "val": 0, "test": 3}
    db.dispose()
    # LENS_MAX_POSES is 100 in the tests: 12 training frames x 8.5 = 102 cameras are refused, x 8.25 = 99 taken.
    refused = submit(api, {**pipeline, "poses": {"preset": "indoor", "ratio": 8.5}})
    assert refused.status_code == 422, refused.text
    issue = refused.json()["detail"][0]
    assert (issue["loc"], issue["type"]) == (["body", "poses", "ratio"], "too_long")
    assert "102 virtual cameras (12 training frames x 8.5) exceed the limit of 100" in issue["msg"]
    assert submit(api, {**pipeline, "poses": {"preset": "indoor", "ratio": 8.25}}).status_code == 202
    checkpoint = {"job_id": nerf_job(api, scene_id)["id"]}  # a poses job finds the scene through its checkpoint
    refused = submit(api, {"kind": "poses", "checkpoint": checkpoint, "preset": "outdoor", "ratio": 8.5})
    assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["body", "ratio"]


def test_the_density_volume_grid_counts_against_its_limit(api, shared_data):
    scene = api.client.post("/v1/scenes", files={"archive": ("k.zip", zip_bytes(seven_scenes_files(shared_data)))})
    scene_id = scene.json()["id"]
    checkpoint = {"job_id": nerf_job(api, scene_id)["id"]}
    indoor = {"kind": "poses", "checkpoint": checkpoint, "preset": "indoor", "n": 10}
    # Not validated yet: only the cube r_v^3 is known, 128^3 = 2,097,152 cells, under LENS_MAX_VOLUME_CELLS (2^26).
    assert submit(api, indoor).status_code == 202
    db = Database(api.server.database_url)
    with db.session() as session:  # a corridor: training cameras along 100 m of x, 1 m of y and z
        row = session.get(Scene, scene_id)
        row.validation_status, row.frames, row.split_sizes = "valid", 15, {"train": 12, "val": 0, "test": 3}
        row.bounds, row.metric_scale = {"min": [0.0, 0.0, 0.0], "max": [100.0, 1.0, 1.0]}, 1.0
    db.dispose()
    # B+ grows by the indoor preset's E_max = 0.2 m: edges 100.4 x 1.4 x 1.4, spacing 1.4 / 128 = 0.0109375, so
    # ceil(100.4 / 0.0109375) = 9,180 cells along x times 128 x 128 = 150,405,120 cells > 67,108,864: refused.
    refused = submit(api, indoor)
    assert refused.status_code == 422, refused.text
    issue = refused.json()["detail"][0]
    assert (issue["loc"], issue["type"]) == (["body", "preset"], "less_than_equal")
    assert "r_v = 128 gives a density volume of 150405120 cells" in issue["msg"]
    assert "LENS_MAX_VOLUME_CELLS" in issue["msg"]
    # r_v = 64: spacing 0.021875, ceil(100.4 / 0.021875) = 4,590 x 64 x 64 = 18,800,640 cells: taken.
    parameters = {"grid": "3d", "r_v": 64, "d_max_m": 0.5, "d_sigma_m": 0.2, "e_max_m": 0.2, "theta_deg": 20.0}
    assert submit(api, {**indoor, "preset": None, "parameters": parameters}).status_code == 202
    # ... and r_v = 128 spelled out is refused naming the parameter.
    refused = submit(api, {**indoor, "preset": None, "parameters": {**parameters, "r_v": 128}})
    assert refused.status_code == 422
    assert refused.json()["detail"][0]["loc"] == ["body", "parameters", "r_v"]


def test_references_are_checked(api, scene_id):
    missing = str(uuid.uuid4())
    checkpoint = nerf_job(api, scene_id)
    cases = [
        ({"kind": "nerf_train", "scene_id": missing}, ["body", "scene_id"], "not_found"),
        (
            {"kind": "poses", "checkpoint": {"job_id": missing}, "preset": "indoor", "n": 3},
            ["body", "checkpoint", "job_id"],
            "not_found",
        ),
        ({"kind": "poses", "checkpoint": {"job_id": checkpoint["id"]}, "preset": "indoor", "n": 3}, None, None),
        (
            {
                "kind": "render",
                "checkpoint": {"job_id": checkpoint["id"]},
                "poses_job_id": checkpoint["id"],
                "resolution": RESOLUTION,
            },
            ["body", "poses_job_id"],
            "wrong_job_kind",
        ),
        (
            {
                "kind": "render",
                "checkpoint": {"uri": "s3://somewhere-else/model"},
                "poses": [IDENTITY],
                "resolution": RESOLUTION,
            },
            ["body", "checkpoint", "uri"],
            "value_error",
        ),
        (
            {"kind": "train_regressor", "scene_id": scene_id, "synthetic": [{"job_id": checkpoint["id"]}], "epochs": 1},
            ["body", "synthetic", 0, "job_id"],
            "wrong_job_kind",
        ),
    ]
    for body, loc, error_type in cases:
        response = submit(api, body)
        if loc is None:
            assert response.status_code == 202, response.text
            continue
        assert response.status_code == 422, (body, response.text)
        assert (response.json()["detail"][0]["loc"], response.json()["detail"][0]["type"]) == (loc, error_type)


def test_invalid_scene_or_dead_checkpoint_is_refused(api, scene_id, shared_data):
    other = api.client.post("/v1/scenes", files={"archive": ("k.zip", zip_bytes(seven_scenes_files(shared_data)))})
    bad_scene = other.json()["id"]
    checkpoint = nerf_job(api, scene_id)
    db = Database(api.server.database_url)
    with db.session() as session:
        from services.db import Scene

        row = session.get(Scene, bad_scene)
        row.validation_status, row.validation_error = "invalid", "kitchen/seq-01/frame-000000.pose.txt:2: NaN"
        session.get(Job, checkpoint["id"]).state = JobState.failed.value
    db.dispose()
    response = submit(api, {"kind": "nerf_train", "scene_id": bad_scene})
    assert response.status_code == 409
    assert (response.json()["error"]["code"], response.json()["error"]["field"]) == ("scene_invalid", "scene_id")
    assert "frame-000000.pose.txt:2" in response.json()["error"]["message"]
    response = submit(api, {"kind": "poses", "checkpoint": {"job_id": checkpoint["id"]}, "preset": "indoor", "n": 1})
    assert response.status_code == 422
    assert response.json()["detail"][0]["type"] == "job_unusable"


def test_get_and_list_jobs(api, scene_id):
    created = [nerf_job(api, scene_id) for _ in range(3)]
    job = api.client.get(f"/v1/jobs/{created[0]['id']}").json()
    assert job["state"] == "queued"
    assert job["progress"] == {"done": 0, "total": 0, "fraction": None}
    assert job["attempts"] == 0 and job["error"] is None
    assert job["timings"]["started_at"] is None and job["timings"]["queued_s"] >= 0
    listed = api.client.get("/v1/jobs", params={"kind": "nerf_train", "scene_id": scene_id, "limit": 2}).json()
    assert len(listed["items"]) == 2 and listed["total"] >= 3
    assert all(item["kind"] == "nerf_train" and item["scene_id"] == scene_id for item in listed["items"])
    # Newest first: the last one created leads.
    assert listed["items"][0]["id"] == created[-1]["id"]
    page2 = api.client.get(
        "/v1/jobs", params={"kind": "nerf_train", "scene_id": scene_id, "limit": 2, "offset": 2}
    ).json()
    assert not {i["id"] for i in page2["items"]} & {i["id"] for i in listed["items"]}
    queued = api.client.get("/v1/jobs", params={"state": "queued", "limit": 200}).json()
    assert all(item["state"] == "queued" for item in queued["items"])
    none = api.client.get("/v1/jobs", params={"scene_id": str(uuid.uuid4())}).json()
    assert (none["total"], none["items"]) == (0, [])


def test_progress_and_error_written_by_a_worker_show(api, scene_id):
    job = submit(
        api,
        {
            "kind": "render",
            "checkpoint": {"job_id": nerf_job(api, scene_id)["id"]},
            "poses": [IDENTITY] * 8,
            "resolution": RESOLUTION,
        },
    ).json()
    db = Database(api.server.database_url)
    with db.session() as session:
        row = session.get(Job, job["id"])
        row.state, row.stage, row.progress_done, row.attempts = JobState.failed.value, "render", 6, 2
        row.error_reason, row.error_message = "worker_lost", "chunk 1 lost its worker twice"
    db.dispose()
    shown = api.client.get(f"/v1/jobs/{job['id']}").json()
    # 6 of 8 poses rendered: fraction 0.75.
    assert shown["progress"] == {"done": 6, "total": 8, "fraction": 0.75}
    assert (shown["state"], shown["stage"], shown["attempts"]) == ("failed", "render", 2)
    assert shown["error"] == {"reason": "worker_lost", "message": "chunk 1 lost its worker twice"}


def test_cancel(api, scene_id):
    job = nerf_job(api, scene_id)
    cancelled = api.client.post(f"/v1/jobs/{job['id']}/cancel")
    assert cancelled.status_code == 200
    assert cancelled.json()["state"] == "cancelled"
    assert cancelled.json()["stages"][0]["state"] == "cancelled"
    assert cancelled.json()["timings"]["finished_at"] is not None
    again = api.client.post(f"/v1/jobs/{job['id']}/cancel")
    assert again.status_code == 409
    assert again.json()["error"]["code"] == "job_finished"


@pytest.mark.parametrize("path", ["/v1/jobs/{id}", "/v1/jobs/{id}/cancel", "/v1/jobs/{id}/artifacts"])
def test_unknown_job_is_404(api, path):
    url = path.format(id=uuid.uuid4())
    response = api.client.post(url) if url.endswith("cancel") else api.client.get(url)
    assert response.status_code == 404
    assert response.json()["error"]["code"] == "not_found"


@pytest.mark.parametrize(
    "params, field",
    [
        ({"state": "sleeping"}, "state"),
        ({"kind": "paint"}, "kind"),
        ({"limit": 0}, "limit"),
        ({"offset": -1}, "offset"),
    ],
)
def test_list_jobs_bad_query_is_422(sqlite_api, params, field):
    response = sqlite_api.client.get("/v1/jobs", params=params)
    assert response.status_code == 422
    assert response.json()["error"]["field"] == field


def test_json_body_over_limit_is_413(sqlite_api):
    # LENS_MAX_REQUEST_BYTES is 64 KiB in the tests; 3000 identity matrices are about 200 KB of JSON.
    body = _render([IDENTITY] * 3000)
    response = submit(sqlite_api, body)
    assert response.status_code == 413
    assert response.json()["error"]["code"] == "content_too_large"


def test_malformed_json_is_422(sqlite_api):
    response = sqlite_api.client.post("/v1/jobs", content=b'{"kind": ', headers={"Content-Type": "application/json"})
    assert response.status_code == 422
    assert response.json()["detail"][0]["type"] == "json_invalid"


def test_broker_down_keeps_the_job_in_the_outbox(no_broker_api, shared_data):
    api = no_broker_api
    scene = api.client.post("/v1/scenes", files={"archive": ("k.zip", zip_bytes(seven_scenes_files(shared_data)))})
    # The scene's validation cannot be queued: the upload is refused as a whole.
    assert scene.status_code == 503
    assert scene.json()["error"]["code"] == "broker_unavailable"
    assert api.client.get("/v1/scenes").json()["total"] == 0
    body = {
        "kind": "render",
        "checkpoint": {"uri": (api.server.workdir / "storage" / "ckpt").as_uri()},
        "poses": [IDENTITY],
        "resolution": RESOLUTION,
    }
    (api.server.workdir / "storage" / "ckpt").write_bytes(b"weights")
    # A job is accepted all the same: it and its dispatch record committed together, and the reconciler sends
    # the record once the broker is back (tests/faults/test_outbox.py). It is queued, not yet dispatched.
    response = submit(api, body)
    assert response.status_code == 202, response.text
    job = response.json()
    assert (job["state"], job["timings"]["dispatched_at"], job["error"]) == ("queued", None, None)
    # With an Idempotency-Key, a replay is the same job (its send is tried again, and fails again).
    keyed = submit(api, body, **{"Idempotency-Key": "retry-me"})
    replay = submit(api, body, **{"Idempotency-Key": "retry-me"})
    assert (keyed.status_code, replay.status_code) == (202, 202)
    assert replay.json()["id"] == keyed.json()["id"] and replay.headers["idempotent-replayed"] == "true"
    listed = api.client.get("/v1/jobs", params={"kind": "render", "state": "queued"}).json()
    assert listed["total"] == 2
    db = Database(api.server.database_url)
    with db.session() as session:
        records = {row.job_id: row for row in session.scalars(select(DispatchRecord))}
    db.dispose()
    # One record per job, unsent; the keyed job's send failed twice (the POST and its replay), the other once.
    assert set(records) == {job["id"], keyed.json()["id"]}
    assert all((record.sent_at, record.task) == (None, "lens.plan_render") for record in records.values())
    assert (records[job["id"]].attempts, records[keyed.json()["id"]].attempts) == (1, 2)
    assert "could not send" in records[job["id"]].last_error
