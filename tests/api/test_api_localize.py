"""POST /v1/regressors/{job_id}/localize with a real uvicorn and a real exported regressor (a tiny CoordiNet
trained on the toy world, exported by lens_core.regress.export): poses equal ONNX Runtime's on the same
preprocessed pixels, the error answers (401, 404, 413, 415, 422 naming each bad file), the LRU model cache, and
the API process never loading torch."""

from __future__ import annotations

import concurrent.futures
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import onnxruntime
import pytest
from farm_servers import REPO_ROOT, ApiServer
from PIL import Image
from regressor_model import INPUT_SIZE, encode, store_regressor, upscaled
from scene_archives import seven_scenes_files, zip_bytes

from lens_core.localizer import resize_image
from services.api.localizer import Regressor, RegressorCache
from services.storage import LocalStore

H, W = INPUT_SIZE


class LocalizeServer:
    """A server, a scene and jobs on it; `job_with_model()` is a queued train_regressor job whose exported
    regressor sits at its store key, as the trainer leaves it."""

    def __init__(self, server: ApiServer, key: str, shared_data: Path, model) -> None:
        self.server = server
        self.model = model
        self.client = httpx.Client(base_url=server.base_url, headers={"Authorization": f"Bearer {key}"}, timeout=60)
        archive = zip_bytes(seven_scenes_files(shared_data))
        scene = self.client.post("/v1/scenes", files={"archive": ("k.zip", archive)})
        assert scene.status_code == 201, scene.text
        self.scene_id = scene.json()["id"]
        self.store = LocalStore(server.workdir / "storage")

    def job(self, kind: str = "train_regressor") -> str:
        body = {"kind": kind, "scene_id": self.scene_id}
        if kind == "train_regressor":
            body["epochs"] = 1
        response = self.client.post("/v1/jobs", json=body)
        assert response.status_code == 202, response.text
        return response.json()["id"]

    def job_with_model(self) -> str:
        job_id = self.job()
        store_regressor(self.store, job_id, self.model)
        return job_id

    def close(self) -> None:
        self.client.close()


@pytest.fixture(scope="module")
def farm(sqlite_api, shared_data, regressor_model):
    served = LocalizeServer(sqlite_api.server, sqlite_api.key, shared_data, regressor_model)
    yield served
    served.close()


@pytest.fixture(scope="module")
def job_id(farm) -> str:
    return farm.job_with_model()


@pytest.fixture(scope="module")
def tight(server_pool, shared_data, regressor_model, tmp_path_factory):
    """A server with small localize limits: 4 images, 60 kB per image, 10,000 pixels, 200 kB per request, one
    cached model."""
    folder = tmp_path_factory.mktemp("localize-tight")
    server = ApiServer(folder, f"sqlite:///{folder / 'lens.db'}", {
        "LENS_LOCALIZE_MAX_IMAGES": "4", "LENS_LOCALIZE_MAX_IMAGE_BYTES": "60000",
        "LENS_LOCALIZE_MAX_IMAGE_PIXELS": "10000", "LENS_LOCALIZE_MAX_REQUEST_BYTES": "200000",
        "LENS_LOCALIZE_MODEL_CACHE": "1",
    })
    served = None
    try:
        served = LocalizeServer(server, server.create_key("tight"), shared_data, regressor_model)
        yield served
    finally:
        if served is not None:
            served.close()
        server.stop()
        server.clear_broker()


def onnx_direct(model_path: Path, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The model run by ONNX Runtime here, on (N, 3, H, W) pixels: position, quaternion, covariance."""
    session = onnxruntime.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    return tuple(session.run(["position", "quaternion", "covariance"], {"image": pixels.astype(np.float32)}))


def preprocessed(pixels: np.ndarray) -> np.ndarray:
    """(h, w, 3) uint8 -> (3, H, W) float32: lens_core.localizer.resize_image, the documented torch-free path."""
    return resize_image(pixels, INPUT_SIZE)


def assert_pose(answer: dict, position: np.ndarray, quaternion: np.ndarray, covariance: np.ndarray) -> None:
    """The answer equals ONNX Runtime's output (float32 outputs printed as float64: equal to 1e-6), and its other
    forms agree with it: x-y-z-w is the same quaternion, the matrix is [R(q) | p], the covariance is SPD."""
    np.testing.assert_allclose(answer["position"], position, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(answer["quaternion_wxyz"], quaternion, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(answer["covariance"], covariance, rtol=1e-6, atol=1e-9)
    w, x, y, z = answer["quaternion_wxyz"]
    assert answer["quaternion_xyzw"] == [x, y, z, w] and w >= 0
    matrix = np.asarray(answer["camera_to_world"])
    assert matrix.shape == (4, 4) and matrix[3].tolist() == [0, 0, 0, 1]
    np.testing.assert_allclose(matrix[:3, 3], answer["position"])
    rotation = matrix[:3, :3]
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
    # R(q) applied to x = (1, 0, 0): its first column, (1 - 2(y^2 + z^2), 2(xy + wz), 2(xz - wy)) for a unit q.
    norm2 = w * w + x * x + y * y + z * z
    first = np.array([1 - 2 * (y * y + z * z) / norm2, 2 * (x * y + w * z) / norm2, 2 * (x * z - w * y) / norm2])
    np.testing.assert_allclose(rotation[:, 0], first, atol=1e-9)
    cov = np.asarray(answer["covariance"])
    assert cov.shape == (6, 6) and np.array_equal(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0


def test_one_raw_image_at_the_input_size(farm, job_id, regressor_model):
    frame = regressor_model.frames[0]  # (32, 48, 3): no resize, the model's own pixels / 255
    response = farm.client.post(f"/v1/regressors/{job_id}/localize?name=frame0.png", content=encode(frame),
                                headers={"Content-Type": "image/png"})
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["job_id"] == job_id
    assert body["model"]["key"] == f"jobs/{job_id}/regressor/regressor.onnx"
    assert (body["model"]["input_height"], body["model"]["input_width"]) == INPUT_SIZE
    assert body["model"]["scene_id"] == "toy-indoor" and body["model"]["backbone"] == "mobilenet_v3_small"
    [answer] = body["images"]
    assert (answer["name"], answer["width"], answer["height"], answer["warnings"]) == ("frame0.png", W, H, [])
    assert 0 < answer["seconds"] <= body["seconds"]
    pixels = frame.transpose(2, 0, 1)[None].astype(np.float32) / 255  # (1, 3, 32, 48)
    position, quaternion, covariance = onnx_direct(regressor_model.path, pixels)
    assert_pose(answer, position[0], quaternion[0], covariance[0])


def test_a_multipart_batch_in_order_with_resizes_and_conversions(farm, job_id, regressor_model):
    frames = regressor_model.frames
    sent = [
        ("big.png", upscaled(frames[1], 3), encode(upscaled(frames[1], 3))),  # 96x144: shrunk 3x
        ("frame2.jpg", frames[2], encode(frames[2], "JPEG", quality=95)),
        ("grey.png", None, encode(frames[3], mode="L")),
        ("wide.png", frames[4][:, :40], encode(np.ascontiguousarray(frames[4][:, :40]))),  # 40x32: stretched
        ("opaque.png", frames[5], encode(frames[5], mode="RGBA")),
        ("frame6.webp", frames[6], encode(frames[6], "WEBP", lossless=True)),
    ]
    files = [("images", (name, data, "application/octet-stream")) for name, _, data in sent]
    response = farm.client.post(f"/v1/regressors/{job_id}/localize", files=files)
    assert response.status_code == 200, response.text
    answers = response.json()["images"]
    assert [a["name"] for a in answers] == [name for name, _, _ in sent]
    assert [(a["width"], a["height"]) for a in answers] == [(144, 96), (48, 32), (48, 32), (40, 32), (48, 32),
                                                           (48, 32)]
    # What the server must have seen: the decoded pixels of each file, resized by the torch-free path.
    decoded = [np.asarray(Image.open(_bytes_io(data)).convert("RGB")) for _, _, data in sent]
    pixels = np.stack([preprocessed(image) for image in decoded])  # (6, 3, 32, 48)
    position, quaternion, covariance = onnx_direct(regressor_model.path, pixels)
    for i, answer in enumerate(answers):
        assert_pose(answer, position[i], quaternion[i], covariance[i])
    warnings = {a["name"]: " | ".join(a["warnings"]) for a in answers}
    assert warnings["big.png"] == "" and warnings["frame2.jpg"] == "" and warnings["frame6.webp"] == ""
    assert "grayscale" in warnings["grey.png"]
    # 40 / 32 = 1.25 against 48 / 32 = 1.5: 17 % off, past the 1 % tolerance.
    assert "image is 40x32 (aspect 1.250)" in warnings["wide.png"] and "stretched" in warnings["wide.png"]
    assert "alpha" in warnings["opaque.png"]
    # The lossless WebP and the upscaled PNG carry exactly the frame's pixels: the same pose as the frame itself.
    single = farm.client.post(f"/v1/regressors/{job_id}/localize", content=encode(frames[6]),
                              headers={"Content-Type": "image/png"}).json()["images"][0]
    np.testing.assert_allclose(single["position"], answers[5]["position"], rtol=1e-6, atol=1e-6)


def _bytes_io(data: bytes):
    import io

    return io.BytesIO(data)


def test_localize_needs_the_api_key(farm, job_id, regressor_model):
    url = f"{farm.server.base_url}/v1/regressors/{job_id}/localize"
    image = encode(regressor_model.frames[0])
    missing = httpx.post(url, content=image, headers={"Content-Type": "image/png"})
    assert missing.status_code == 401 and missing.json()["error"]["code"] == "unauthorized"
    assert missing.headers["www-authenticate"] == "Bearer"
    wrong = httpx.post(url, content=image, headers={"Content-Type": "image/png", "Authorization": "Bearer lens_x"})
    assert wrong.status_code == 401


def test_unknown_jobs_and_jobs_without_a_model_are_404(farm, regressor_model):
    image = encode(regressor_model.frames[0])
    headers = {"Content-Type": "image/png"}
    unknown = farm.client.post("/v1/regressors/no-such-job/localize", content=image, headers=headers)
    assert unknown.status_code == 404 and unknown.json()["error"]["message"] == "no job with id 'no-such-job'"
    untrained = farm.job()  # queued: its trainer has not run, so no regressor.onnx
    response = farm.client.post(f"/v1/regressors/{untrained}/localize", content=image, headers=headers)
    assert response.status_code == 404
    assert response.json()["error"]["message"] == (
        f"job {untrained} (queued) has no exported regressor at jobs/{untrained}/regressor/regressor.onnx")
    nerf = farm.job("nerf_train")
    response = farm.client.post(f"/v1/regressors/{nerf}/localize", content=image, headers=headers)
    assert response.status_code == 404 and "is a nerf_train job" in response.json()["error"]["message"]


def _issues(response: httpx.Response) -> list[tuple[list, str, str]]:
    assert response.status_code == 422, response.text
    body = response.json()
    assert body["error"]["code"] == "validation_error"
    return [(issue["loc"], issue["type"], issue["msg"]) for issue in body["detail"]]


def test_bad_images_are_422_naming_each_file(farm, job_id, regressor_model):
    frame = regressor_model.frames[0]
    png = encode(frame)
    cmyk = encode(frame, "JPEG", mode="CMYK")
    sixteen = _png16(frame)
    transparent = _transparent_png(frame)
    files = [
        ("images", ("ok.png", png)),
        ("images", ("notes.txt", b"these are not pixels")),
        ("images", ("cut.png", png[: len(png) // 2])),
        ("images", ("print.jpg", cmyk)),
        ("images", ("deep.png", sixteen)),
        ("images", ("glass.png", transparent)),
    ]
    issues = _issues(farm.client.post(f"/v1/regressors/{job_id}/localize", files=files))
    assert [(loc, kind) for loc, kind, _ in issues] == [
        (["body", "images", 1], "not_an_image"),
        (["body", "images", 2], "corrupt_image"),
        (["body", "images", 3], "unsupported_mode"),
        (["body", "images", 4], "unsupported_mode"),
        (["body", "images", 5], "unsupported_mode"),
    ]
    messages = [msg for _, _, msg in issues]
    assert messages[0] == "notes.txt: not a PNG, JPEG, WebP or BMP image"
    assert messages[1].startswith("cut.png: truncated or corrupt PNG data")
    assert messages[2].startswith("print.jpg: mode CMYK")
    assert messages[3].startswith("deep.png: mode I;16") and "16-bit" in messages[3]
    assert messages[4].startswith("glass.png: mode RGBA: the image has transparent pixels")

    raw = farm.client.post(f"/v1/regressors/{job_id}/localize", content=b"GIF89a not really",
                           headers={"Content-Type": "image/png"})
    assert _issues(raw) == [(["body"], "not_an_image", "image: not a PNG, JPEG, WebP or BMP image")]
    assert raw.json()["error"]["message"] == "body: image: not a PNG, JPEG, WebP or BMP image"
    empty = farm.client.post(f"/v1/regressors/{job_id}/localize", content=b"", headers={"Content-Type": "image/png"})
    assert _issues(empty)[0][1] == "empty_image"


def test_a_decompression_bomb_is_refused_from_its_header(farm, job_id):
    # 6000 x 5000 = 30,000,000 pixels > the default limit of 25,000,000; all black, so the PNG is ~30 kB.
    bomb = encode(np.zeros((5000, 6000, 3), dtype=np.uint8), compress_level=9)
    assert len(bomb) < 200_000
    [(loc, kind, message)] = _issues(farm.client.post(f"/v1/regressors/{job_id}/localize", content=bomb,
                                                      headers={"Content-Type": "image/png"}))
    assert kind == "image_too_large"
    assert message == "image: 6000x5000 = 30000000 pixels exceed the limit of 25000000"


def test_limits_on_files_bytes_and_pixels(tight, regressor_model):
    job = tight.job_with_model()
    url = f"/v1/regressors/{job}/localize"
    png = encode(regressor_model.frames[0])  # 48 x 32 = 1,536 pixels
    five = [("images", (f"{i}.png", png)) for i in range(5)]
    [(loc, kind, message)] = _issues(tight.client.post(url, files=five))
    assert (loc, kind, message) == (["body", "images"], "too_many_files",
                                    "more than 4 images in one request; send at most 4")
    four = tight.client.post(url, files=five[:4])
    assert four.status_code == 200 and len(four.json()["images"]) == 4
    # 120 x 90 = 10,800 pixels > 10,000.
    large = encode(upscaled(regressor_model.frames[0], 3)[:90, :120])
    [(_, kind, message)] = _issues(tight.client.post(url, files=[("images", ("ok.png", png)),
                                                                ("images", ("large.png", large))]))
    assert kind == "image_too_large" and message == "large.png: 120x90 = 10800 pixels exceed the limit of 10000"
    noise = np.random.default_rng(0).integers(0, 256, (150, 200, 3), dtype=np.uint8)  # 90 kB of noise
    heavy = encode(noise, compress_level=0)
    assert len(heavy) > 60_000  # refused by its size, before anything is decoded
    [(_, kind, message)] = _issues(tight.client.post(url, content=heavy, headers={"Content-Type": "image/png"}))
    assert kind == "image_too_large" and message.endswith("the limit is 60000 per image")
    over = tight.client.post(url, files=[("images", (f"{i}.png", heavy)) for i in range(4)])
    assert over.status_code == 413 and over.json()["error"]["code"] == "content_too_large"
    text = tight.client.post(url, files=[("images", ("ok.png", png))], data={"note": "hello"})
    assert _issues(text) == [(["body", "note"], "unexpected_field",
                              "unexpected text field: send the images as file parts")]
    none = tight.client.post(url, content=b"--x--\r\n", headers={"Content-Type": "multipart/form-data; boundary=x"})
    assert _issues(none)[0][1] == "missing"
    json_body = tight.client.post(url, json={"image": "base64?"})
    assert json_body.status_code == 415 and json_body.json()["error"]["code"] == "unsupported_media_type"


def test_the_model_cache_keeps_the_most_recent_models(tight, regressor_model):
    # LENS_LOCALIZE_MODEL_CACHE=1: two jobs in turn reload each other's model; the answers do not change.
    first, second = tight.job_with_model(), tight.job_with_model()
    png = encode(regressor_model.frames[7])
    answers = [tight.client.post(f"/v1/regressors/{job}/localize", content=png,
                                 headers={"Content-Type": "image/png"}).json()["images"][0]["position"]
               for job in (first, second, first, second)]
    assert answers[0] == answers[1] == answers[2] == answers[3]


def test_regressor_cache_is_lru_and_loads_once(regressor_model):
    loads: list[str] = []

    def loader(job_id: str):
        def load() -> Regressor:
            loads.append(job_id)
            return Regressor(regressor_model.data, threads=1)
        return load

    cache = RegressorCache(capacity=2)
    a = cache.get("a", loader("a"))
    cache.get("b", loader("b"))
    assert cache.get("a", loader("a")) is a  # a is now the most recent: b goes first
    cache.get("c", loader("c"))
    assert "b" not in cache and "a" in cache and "c" in cache and len(cache) == 2
    cache.get("b", loader("b"))
    assert loads == ["a", "b", "c", "b"]
    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        models = list(pool.map(lambda _: cache.get("d", loader("d")), range(8)))
    assert loads.count("d") == 1 and all(model is models[0] for model in models)


def test_concurrent_requests_agree(farm, job_id, regressor_model):
    png = encode(regressor_model.frames[8])

    def ask(_: int) -> list[float]:
        response = farm.client.post(f"/v1/regressors/{job_id}/localize", content=png,
                                    headers={"Content-Type": "image/png"})
        assert response.status_code == 200, response.text
        return response.json()["images"][0]["position"]

    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        positions = list(pool.map(ask, range(16)))
    assert all(position == positions[0] for position in positions)


def test_the_api_process_never_loads_torch(farm, job_id, regressor_model):
    # After a localize request, the uvicorn process has ONNX Runtime mapped and no part of torch.
    response = farm.client.post(f"/v1/regressors/{job_id}/localize", content=encode(regressor_model.frames[0]),
                                headers={"Content-Type": "image/png"})
    assert response.status_code == 200
    maps = Path(f"/proc/{farm.server.process.pid}/maps").read_text()
    assert "onnxruntime" in maps
    assert "libtorch" not in maps and "/torch/" not in maps


def test_running_a_regressor_in_a_fresh_interpreter_imports_no_torch(regressor_model):
    code = (
        "import sys\n"
        "from pathlib import Path\n"
        "import numpy as np\n"
        "import services.api.routes.regressors, services.api.images\n"
        "from services.api.localizer import Regressor\n"
        f"model = Regressor(Path({str(regressor_model.path)!r}).read_bytes(), threads=1)\n"
        f"poses = model.run(np.zeros((2, 3, {H}, {W}), np.float32))\n"
        "assert poses.covariance.shape == (2, 6, 6)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'torchvision', 'onnx', 'workers'))\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stdout + result.stderr


def _png16(frame: np.ndarray) -> bytes:
    """A 16-bit grayscale PNG (PIL mode I;16) of the frame's green channel."""
    import io

    deep = Image.fromarray(frame[:, :, 1].astype(np.uint16) * 257)
    assert deep.mode == "I;16"
    out = io.BytesIO()
    deep.save(out, "PNG")
    return out.getvalue()


def _transparent_png(frame: np.ndarray) -> bytes:
    rgba = np.dstack([frame, np.full(frame.shape[:2], 255, dtype=np.uint8)])
    rgba[0, 0, 3] = 0  # one transparent pixel
    return encode(rgba)
