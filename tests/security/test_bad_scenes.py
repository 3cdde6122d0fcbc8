"""Scenes that pass the upload checks (a known layout, safe members) but whose content is wrong: the validation
worker marks each invalid with a message naming the file, the field and the problem, and a job on it is a 422
naming the same. (Corrupt archives, zip-slip members, links, decompression bombs, NaN / infinite poses in job
bodies, absurd render resolutions and unknown ids are refused at the API: tests/api/test_api_scenes.py,
test_api_jobs.py, test_api_auth.py.)"""

from __future__ import annotations

import json
import math
import time

import pytest
from scene_archives import png_bytes, seven_scenes_files, zip_bytes

pytestmark = pytest.mark.slow


def nerfstudio_files(change=None, images: int = 3) -> dict[str, bytes]:
    """A 3-frame nerfstudio scene of 8x6 images, then `change(document, files)`."""
    frames = [{"file_path": f"images/{i}.png",
               "transform_matrix": [[1, 0, 0, float(i)], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}
              for i in range(3)]
    document = {"fl_x": 10.0, "fl_y": 10.0, "cx": 4.0, "cy": 3.0, "w": 8, "h": 6, "frames": frames}
    files = {f"scene/images/{i}.png": png_bytes(8, 6) for i in range(images)}
    if change is not None:
        change(document, files)
    files["scene/transforms.json"] = json.dumps(document).encode()
    return files


def _set(path: list, value):
    def change(document, files):
        target = document
        for part in path[:-1]:
            target = target[part]
        target[path[-1]] = value
    return change


def seven_scenes_without_a_pose(shared_data) -> dict[str, bytes]:
    """The real 7-Scenes subset (2 train frames, 1 test) with the pose file of frame 1 left out."""
    files = seven_scenes_files(shared_data)
    del files["kitchen/seq-01/frame-000001.pose.txt"]
    return files


BAD_SCENES = {
    # Python's json writes NaN and Infinity literally, as many exporters do.
    "nan-pose": (nerfstudio_files(_set(["frames", 1, "transform_matrix", 0, 3], math.nan)),
                 "scene/transforms.json: frames[1].transform_matrix: NaN or infinite entries"),
    "infinite-pose": (nerfstudio_files(_set(["frames", 2, "transform_matrix", 2, 3], math.inf)),
                      "scene/transforms.json: frames[2].transform_matrix: NaN or infinite entries"),
    # An image no frame points at is not part of the scene: valid, with the 2 posed frames.
    "image-without-pose": (nerfstudio_files(lambda document, files: document["frames"].pop()), None),
    "pose-without-image": (nerfstudio_files(images=2),
                           "scene/transforms.json: frames[2].file_path: image file scene/images/2.png does not exist"),
    "no-frames": (nerfstudio_files(_set(["frames"], [])),
                  "scene/transforms.json: frames: expected a non-empty list of frames"),
    # The images are 8x6, the file claims 100000 x 100000 = 10^10 pixels, over LENS_MAX_IMAGE_PIXELS (400,000).
    "absurd-resolution": (nerfstudio_files(lambda document, files: document.update(w=100_000, h=100_000)),
                          "images/0.png: camera of 100000x100000 = 10000000000 pixels exceeds the limit of 400000 "
                          "(LENS_MAX_IMAGE_PIXELS)"),
}


def wait_validated(secure_api, scene_id: str) -> dict:
    deadline = time.monotonic() + 60
    while (scene := secure_api.client.get(f"/v1/scenes/{scene_id}").json())["validation"]["status"] == "pending":
        assert time.monotonic() < deadline, scene
        time.sleep(0.1)
    return scene


def test_wrong_scene_content_is_invalid_and_named(secure_api, shared_data):
    uploaded = {}
    scenes = {**BAD_SCENES, "7scenes-image-without-pose": (
        seven_scenes_without_a_pose(shared_data), "kitchen/seq-01/frame-000001.pose.txt: pose file missing")}
    for name, (files, _) in scenes.items():
        response = secure_api.client.post("/v1/scenes", files={"archive": (f"{name}.zip", zip_bytes(files))})
        assert response.status_code == 201, (name, response.text)
        uploaded[name] = response.json()["id"]
    for name, (_, message) in scenes.items():
        scene = wait_validated(secure_api, uploaded[name])
        if message is None:
            assert scene["validation"]["status"] == "valid" and scene["frames"] == 2, scene
            continue
        assert scene["validation"] == {**scene["validation"], "status": "invalid", "error": message}, name
        # A job on it is refused at once (409: the scene is in a state no job can use), naming the field and the
        # scene's problem.
        response = secure_api.client.post("/v1/jobs", json={"kind": "nerf_train", "scene_id": uploaded[name]})
        assert response.status_code == 409, response.text
        error = response.json()["error"]
        assert (error["code"], error["field"]) == ("scene_invalid", "scene_id") and error["message"] == (
            f"scene_id: scene {uploaded[name]} failed validation: {message}")
