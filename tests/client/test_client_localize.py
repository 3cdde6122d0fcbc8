"""`LensClient.localize` and `lens farm localize` against the real API (uvicorn, no worker: tests/client/minifarm.py
IdleFarm) holding a real exported regressor (tests/api/regressor_model.py) under a train_regressor job's key."""

from __future__ import annotations

import csv
import io
import json
import subprocess

import numpy as np
import onnxruntime
import pytest
from minifarm import LENS, REPO_ROOT
from regressor_model import encode, store_regressor, upscaled

from lens_client import InvalidRequest, Localization, NotFound
from lens_core.localizer import resize_image
from services.storage import LocalStore

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def job_id(idle, regressor_model) -> str:
    with idle.client() as client:
        job = client.create_job({"kind": "train_regressor", "scene_id": idle.scene_id, "epochs": 1})
    store_regressor(LocalStore(idle.storage), job.id, regressor_model)
    return job.id


@pytest.fixture(scope="module")
def frames_folder(regressor_model, tmp_path_factory):
    """frames/000.png ... 003.png (the toy world's first 4 frames) and frames/big/004.png (frame 4, upscaled 2x)."""
    folder = tmp_path_factory.mktemp("localize") / "frames"
    (folder / "big").mkdir(parents=True)
    for i in range(4):
        (folder / f"{i:03d}.png").write_bytes(encode(regressor_model.frames[i]))
    (folder / "big" / "004.png").write_bytes(encode(upscaled(regressor_model.frames[4], 2)))
    (folder / "notes.txt").write_text("not an image: skipped when the folder is given")
    return folder


def direct(regressor_model, images: list[np.ndarray]) -> tuple[np.ndarray, ...]:
    """ONNX Runtime here on the same preprocessed pixels (lens_core.localizer.resize_image)."""
    session = onnxruntime.InferenceSession(str(regressor_model.path), providers=["CPUExecutionProvider"])
    pixels = np.stack([resize_image(image, (32, 48)) for image in images])  # (N, 3, 32, 48)
    return tuple(session.run(["position", "quaternion", "covariance"], {"image": pixels}))


def test_localize_paths_bytes_and_named_bytes_in_batches(idle, job_id, regressor_model, frames_folder):
    frames = regressor_model.frames
    images = [frames_folder / "000.png", encode(frames[1]), ("two.png", encode(frames[2])),
              frames_folder / "big" / "004.png"]
    with idle.client() as client:
        whole = client.localize(job_id, *images)
        batched = client.localize(job_id, *images, batch=3)  # two requests of 3 and 1 images
    assert isinstance(whole, Localization) and whole.job_id == job_id
    assert [image.name for image in whole.images] == ["000.png", "image-1", "two.png", "004.png"]
    assert [image.name for image in batched.images] == [image.name for image in whole.images]
    assert whole.model.input_width == 48 and whole.model.input_height == 32
    assert (whole.images[3].width, whole.images[3].height) == (96, 64)
    position, quaternion, covariance = direct(regressor_model, [frames[0], frames[1], frames[2],
                                                                upscaled(frames[4], 2)])
    for i, image in enumerate(whole.images):
        np.testing.assert_allclose(image.position, position[i], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(image.quaternion_wxyz, quaternion[i], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(image.covariance, covariance[i], rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(batched.images[i].position, image.position, rtol=1e-6, atol=1e-6)
        # The standard deviations are the square roots of the covariance's diagonal.
        assert image.translation_std == pytest.approx([covariance[i][k][k] ** 0.5 for k in range(3)], rel=1e-6)


def test_localize_errors_are_typed(idle, job_id, regressor_model):
    with idle.client() as client:
        with pytest.raises(InvalidRequest) as bad:
            client.localize(job_id, encode(regressor_model.frames[0]), ("notes.txt", b"plain text"))
        with pytest.raises(NotFound) as missing:
            client.localize(idle.queued_job(), encode(regressor_model.frames[0]))
        with pytest.raises(FileNotFoundError):
            client.localize(job_id, "no/such/image.png")
    assert bad.value.status == 422 and bad.value.field == "images[1]"
    assert bad.value.detail[0].msg == "notes.txt: not a PNG, JPEG, WebP or BMP image"
    assert missing.value.status == 404 and "is a nerf_train job" in missing.value.message


def lens_farm(idle, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([LENS, "farm", "localize", *args], cwd=REPO_ROOT, env=idle.cli_env(), capture_output=True,
                          text=True, timeout=120)


def test_lens_farm_localize_text_json_and_csv(idle, job_id, regressor_model, frames_folder):
    # A folder (its 5 images, recursively, sorted; notes.txt skipped), then a quoted glob and a file.
    args = (job_id, str(frames_folder), str(frames_folder / "00[12].png"), str(frames_folder / "003.png"))
    as_json, as_csv, as_text = (lens_farm(idle, *args, *flag) for flag in (["--json"], ["--csv"], []))
    for result in (as_json, as_csv, as_text):
        assert result.returncode == 0, result.stderr
    answer = json.loads(as_json.stdout)
    names = [image["name"] for image in answer["images"]]
    assert names == ["000.png", "001.png", "002.png", "003.png", "004.png", "001.png", "002.png", "003.png"]
    rows = list(csv.DictReader(io.StringIO(as_csv.stdout)))
    assert [row["name"] for row in rows] == [str(frames_folder / name) for name in
                                             ("000.png", "001.png", "002.png", "003.png", "big/004.png", "001.png",
                                              "002.png", "003.png")]
    for row, image in zip(rows, answer["images"], strict=True):
        assert [float(row[k]) for k in ("x", "y", "z")] == pytest.approx(image["position"], rel=1e-6)
        assert [float(row[k]) for k in ("qw", "qx", "qy", "qz")] == pytest.approx(image["quaternion_wxyz"], rel=1e-6)
        assert float(row["var_rot_z"]) == pytest.approx(image["covariance"][5][5], rel=1e-6)
    # The same image gives the same pose wherever it comes in the request.
    assert answer["images"][1]["position"] == pytest.approx(answer["images"][5]["position"], rel=1e-6)
    lines = as_text.stdout.splitlines()
    assert lines[0].split() == ["IMAGE", "X", "Y", "Z", "QW", "QX", "QY", "QZ", "SIGMA_T_M", "SIGMA_R_DEG", "MS"]
    first = lines[1].split()
    assert first[0] == str(frames_folder / "000.png")
    assert float(first[1]) == pytest.approx(answer["images"][0]["position"][0], abs=1e-4)  # printed to 4 places
    # SIGMA_T_M: sqrt of the mean of the x, y, z variances, printed to 3 places.
    variances = [answer["images"][0]["covariance"][k][k] for k in range(3)]
    assert float(first[8]) == pytest.approx((sum(variances) / 3) ** 0.5, abs=1e-3)
    assert "8 images localized by" in as_text.stderr


def test_lens_farm_localize_names_bad_files_and_missing_paths(idle, job_id, tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n and then nothing")
    result = lens_farm(idle, job_id, str(bad))
    assert result.returncode == 1
    assert "422 validation_error: images[0]: broken.png:" in result.stderr
    missing = lens_farm(idle, job_id, str(tmp_path / "nothing-*.png"))
    assert missing.returncode == 2 and "no file matches" in missing.stderr
