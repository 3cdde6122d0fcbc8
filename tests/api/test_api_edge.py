"""Control characters in the URL and in upload names: 422 at the edge (or a cleaned name), never a 500.

PostgreSQL refuses NUL in text, so before these checks a `%00` in an id reached the database and came back
as a 500; both databases are tried.
"""

from __future__ import annotations

import pytest
from scene_archives import zip_bytes

from services.api.edge import url_issues

SCENE = zip_bytes({"scene/transforms.json": b"{}"})


@pytest.mark.parametrize(
    "path, query, expected",
    [
        ("/v1/jobs/abc", b"", []),
        ("/v1/jobs/a\x00b", b"", [(["path"], "U+0000")]),
        ("/v1/scenes", b"after=%00", [(["query", "after"], "U+0000")]),
        ("/v1/scenes", b"limit=5&after=x%1Fy", [(["query", "after"], "U+001F")]),
        ("/v1/scenes", b"a%7Fb=1", [(["query", "a?b"], "U+007F")]),  # DEL in a name; the name is shown cleaned
        ("/v1/scenes", b"after=caf%C3%A9", []),  # UTF-8 text is not a control character
    ],
)
def test_url_issues(path, query, expected):
    issues = url_issues(path, query)
    assert [(issue.loc, issue.msg.split("character ")[1][:6]) for issue in issues] == expected


@pytest.mark.parametrize(
    "method, url, field",
    [
        ("GET", "/v1/jobs/%00", "path"),
        ("GET", "/v1/scenes/abc%00def", "path"),
        ("DELETE", "/v1/scenes/%00", "path"),
        ("POST", "/v1/jobs/%00/cancel", "path"),
        ("GET", "/v1/jobs/%00/artifacts", "path"),
        ("GET", "/v1/artifacts/jobs/%00/metrics.json", "path"),
        ("GET", "/v1/scenes?after=%00", "after"),
        ("GET", "/v1/jobs?state=%00", "state"),
    ],
)
def test_control_characters_in_the_url_are_422(api, method, url, field):
    response = api.client.request(method, url)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == "validation_error" and error["field"] == field
    assert "control character U+0000" in error["message"]


def test_upload_names_with_control_characters(api):
    before = api.client.get("/v1/scenes").json()["total"]
    refused = api.client.post("/v1/scenes", files={"archive": ("s.zip", SCENE, "application/zip")},
                              data={"name": "bad\x00name"})
    assert refused.status_code == 422, refused.text
    assert refused.json()["error"]["field"] == "name"
    assert api.client.get("/v1/scenes").json()["total"] == before  # nothing stored for the refused upload
    # httpx would percent-encode the controls of a file name: the part is written by hand, with the raw bytes.
    body = (b"--b0undary\r\nContent-Disposition: form-data; name=\"archive\"; filename=\"my\x00scene\x07.zip\"\r\n"
            b"Content-Type: application/zip\r\n\r\n" + SCENE + b"\r\n--b0undary--\r\n")
    cleaned = api.client.post("/v1/scenes", content=body,
                              headers={"Content-Type": "multipart/form-data; boundary=b0undary"})
    assert cleaned.status_code == 201, cleaned.text
    assert cleaned.json()["name"] == "my_scene_"  # "my\0scene\a.zip": both controls -> "_", then ".zip" dropped


CHECKPOINT = {"uri": "s3://x/y"}
IDENTITY = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


@pytest.mark.parametrize(
    "body, loc, character",
    [
        ({"kind": "nerf_train", "scene_id": "\u0000"}, ["body", "scene_id"], "U+0000"),
        ({"kind": "nerf_train", "scene_id": "abc\u0000def"}, ["body", "scene_id"], "U+0000"),
        ({"kind": "train_regressor", "scene_id": "s\u001b", "epochs": 1}, ["body", "scene_id"], "U+001B"),
        ({"kind": "poses", "checkpoint": {"job_id": "j\u0000"}, "preset": "indoor", "n": 5},
         ["body", "checkpoint", "job_id"], "U+0000"),
        ({"kind": "poses", "checkpoint": {"uri": "s3://x/\u0000"}, "preset": "indoor", "n": 5},
         ["body", "checkpoint", "uri"], "U+0000"),
        ({"kind": "render", "checkpoint": CHECKPOINT, "poses_job_id": "p\u007f", "resolution": {"width": 8,
                                                                                             "height": 8}},
         ["body", "poses_job_id"], "U+007F"),
        ({"kind": "train_regressor", "scene_id": "s", "epochs": 1, "synthetic": [{"job_id": "ok"},
                                                                                 {"job_id": "\u0000"}]},
         ["body", "synthetic", 1, "job_id"], "U+0000"),
        ({"kind": "pipeline", "scene_id": "\u0000", "poses": {"preset": "indoor", "n": 5},
          "render": {"resolution": {"width": 8, "height": 8}}, "regressor": {"epochs": 1}},
         ["body", "scene_id"], "U+0000"),
    ],
)
def test_control_characters_in_a_job_body_are_422(api, body, loc, character):
    # Before: a NUL id reached PostgreSQL's lookup of the scene or job and came back as a 500.
    response = api.client.post("/v1/jobs", json=body)
    assert response.status_code == 422, response.text
    issue = response.json()["detail"][0]
    assert (issue["loc"], issue["type"]) == (loc, "control_character")
    assert f"control character {character}" in issue["msg"]


@pytest.mark.parametrize(
    "body, field",
    [
        ({"uri": "file:///scene\u0000.zip"}, "uri"),
        ({"uri": "s3://lens/scene.zip", "name": "kitchen\u0000"}, "name"),
        ({"uri": "s3://lens/scene.zip", "name": "tab\there"}, "name"),
    ],
)
def test_control_characters_in_a_scene_body_are_422(api, body, field):
    before = api.client.get("/v1/scenes").json()["total"]
    response = api.client.post("/v1/scenes", json=body)
    assert response.status_code == 422, response.text
    error, issue = response.json()["error"], response.json()["detail"][0]
    assert (error["field"], issue["loc"], issue["type"]) == (field, ["body", field], "control_character")
    assert api.client.get("/v1/scenes").json()["total"] == before
