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
