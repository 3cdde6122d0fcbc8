"""A real exported regressor for the localize tests (tests/api, tests/client, tests/dashboard): a tiny CoordiNet
(MobileNetV3-small, 32x48 input) trained for 2 steps on 8 frames of the indoor toy world, exported to ONNX by
`lens_core.regress.export.export_onnx`. Built once per pytest session (kept in `config.stash`), whichever test
asks first; `store_regressor` puts it where a farm job's trainer leaves it."""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from services.storage import ObjectStore
from services.storage.keys import regressor_key

INPUT_SIZE = (32, 48)
"""(height, width) of the tiny model's input."""
MODEL_FILE = "regressor.onnx"


@dataclass(frozen=True)
class ExportedRegressor:
    path: Path
    """The .onnx file."""
    frames: tuple[np.ndarray, ...]
    """The toy world's 12 frames, (32, 48, 3) uint8 each: images at the model's input size."""

    @property
    def data(self) -> bytes:
        return self.path.read_bytes()


_MODEL = pytest.StashKey[ExportedRegressor]()


def exported_regressor(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> ExportedRegressor:
    stash = request.config.stash
    if _MODEL not in stash:
        import torch

        from lens_core.datasets.toyworld import make_scene
        from lens_core.regress import CoordiNetConfig, RegressConfig, TrainConfig, train_regressor
        from lens_core.regress.export import export_onnx

        torch.set_num_threads(1)
        folder = tmp_path_factory.mktemp("regressor")
        scene = make_scene("indoor", n_train=8, n_test=4, width=INPUT_SIZE[1], height=INPUT_SIZE[0])
        model = CoordiNetConfig(backbone="mobilenet_v3_small", image_height=INPUT_SIZE[0], image_width=INPUT_SIZE[1],
                                head_channels=(32,))
        config = RegressConfig(model=model, train=TrainConfig(epochs=1, batch_size=4))  # 8 frames: 2 steps
        result = train_regressor(scene, [], config, folder / "checkpoint", progress=False)
        path = export_onnx(result.folder, folder / MODEL_FILE, scene_id="toy-indoor")
        frames = tuple(_uint8(scene.image(i)) for i in range(len(scene)))
        stash[_MODEL] = ExportedRegressor(path, frames)
    return stash[_MODEL]


def _uint8(image: np.ndarray) -> np.ndarray:
    array = np.asarray(image)
    if array.dtype != np.uint8:
        array = np.round(np.clip(array, 0.0, 1.0) * 255.0).astype(np.uint8)
    return array


def store_regressor(store: ObjectStore, job_id: str, model: ExportedRegressor) -> str:
    """Put the model at the job's `regressor/regressor.onnx` key (as the trainer task does); the key."""
    key = regressor_key(job_id, MODEL_FILE)
    store.put_bytes(key, model.data, "application/octet-stream")
    return key


def encode(pixels: np.ndarray, fmt: str = "PNG", mode: str | None = None, **params) -> bytes:
    """An image file of `pixels` ((h, w, 3) uint8) in `fmt`, converted to `mode` first when given."""
    image = Image.fromarray(pixels)
    if mode is not None:
        image = image.convert(mode)
    out = io.BytesIO()
    image.save(out, fmt, **params)
    return out.getvalue()


def upscaled(pixels: np.ndarray, factor: int) -> np.ndarray:
    """(h, w, 3) -> (factor h, factor w, 3) by repeating pixels (an image the server must shrink back)."""
    return np.repeat(np.repeat(pixels, factor, axis=0), factor, axis=1)


@pytest.fixture(scope="session")
def regressor_model(request, tmp_path_factory) -> ExportedRegressor:
    return exported_regressor(request, tmp_path_factory)
