"""Object keys never hold a user's string: scene names and archive file names of every kind (path traversal,
separators, unicode, URL escapes, control characters) are fuzzed into real uploads, and every object in the
store is keyed by server-made ids only."""

from __future__ import annotations

import re
import uuid

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scene_archives import zip_bytes

from services.storage.keys import SCENES

pytestmark = pytest.mark.slow

UUID = r"[0-9a-f]{8}-[0-9a-f]{4}-4[0-9a-f]{3}-[89ab][0-9a-f]{3}-[0-9a-f]{12}"
SERVER_KEY = re.compile(rf"{SCENES}/{UUID}/(archive\.(zip|tar)|manifest\.json)|jobs/{UUID}/[A-Za-z0-9._/-]+")
"""Every key the server writes: an id it generated, then names from services/storage/keys.py."""
HOSTILE = st.sampled_from(["../../etc/passwd", "/abs/path", "..", ".", "a/../../b", "scenes/other/archive.zip",
                           "%2e%2e%2f", "C:\\windows\\system32", "name with spaces", "🙂 unicode ünïcödé",
                           "tab\there", "semi;colon", "x" * 200, "manifest.json", "archive.zip"])
NAMES = st.one_of(HOSTILE, st.text(min_size=1, max_size=60))
SCENE = zip_bytes({"scene/transforms.json": b"{}"})  # passes the upload checks (validation happens later)


def store_keys(secure_api) -> list[str]:
    root = secure_api.server.workdir / "storage"
    return sorted(path.relative_to(root).as_posix() for path in root.rglob("*") if path.is_file())


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(filename=NAMES, name=st.one_of(st.none(), NAMES))
def test_scene_names_never_reach_object_keys(secure_api, filename, name):
    data = {} if name is None else {"name": name}
    response = secure_api.client.post("/v1/scenes", files={"archive": (filename, SCENE, "application/zip")}, data=data)
    assert response.status_code < 500, response.text
    if response.status_code != 201:
        assert response.status_code in (400, 413, 422) and response.json()["error"]["message"]
        return
    scene = response.json()
    assert uuid.UUID(scene["id"]).version == 4
    assert scene["archive"]["key"] == f"{SCENES}/{scene['id']}/archive.zip"
    keys = [key for key in store_keys(secure_api) if key.startswith(f"{SCENES}/{scene['id']}/")]
    assert keys == [f"{SCENES}/{scene['id']}/archive.zip", f"{SCENES}/{scene['id']}/manifest.json"]
    if name is not None:  # the name is kept as data, shown back as given
        assert scene["name"] == name


def test_every_stored_key_is_built_from_server_ids(secure_api):
    keys = store_keys(secure_api)
    assert keys  # the uploads above (and the other security tests) stored objects
    assert [key for key in keys if not SERVER_KEY.fullmatch(key)] == []
