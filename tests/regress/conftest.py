"""A toy world on disk, a tiny CoordiNet trained on it and its ONNX export, built once per session for the
localize and export tests (a MobileNetV3-small at 32x48, 3 epochs of 2 steps on 8 frames: a few seconds)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from lens_core.datasets import load_scene
from lens_core.datasets.toyworld import make_scene, write_scene
from lens_core.regress import AugmentConfig, CoordiNetConfig, RegressConfig, TrainConfig, train_regressor
from lens_core.regress.export import export_onnx

INPUT_SIZE = (32, 48)
"""(height, width) of the tiny regressor's input; the toy world's frames have this size."""


def tiny_localizer_config() -> RegressConfig:
    model = CoordiNetConfig(backbone="mobilenet_v3_small", image_height=INPUT_SIZE[0], image_width=INPUT_SIZE[1],
                            head_channels=(32,))
    return RegressConfig(model=model, train=TrainConfig(epochs=3, batch_size=4, augment=AugmentConfig(0, 0, 0, 0)))


@pytest.fixture(scope="session")
def toy_scene_dir(tmp_path_factory) -> Path:
    """The indoor toy world, 8 train and 4 test frames of 48x32, written as PNG files with transforms.json."""
    folder = tmp_path_factory.mktemp("toy") / "indoor"
    write_scene(make_scene("indoor", n_train=8, n_test=4, width=INPUT_SIZE[1], height=INPUT_SIZE[0]), folder,
                progress=False)
    return folder


@pytest.fixture(scope="session")
def localize_checkpoint(toy_scene_dir, tmp_path_factory) -> Path:
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("localize") / "checkpoint"
    return train_regressor(load_scene(toy_scene_dir), [], tiny_localizer_config(), folder, progress=False).folder


@pytest.fixture(scope="session")
def exported_onnx(localize_checkpoint) -> Path:
    return export_onnx(localize_checkpoint, localize_checkpoint.parent / "regressor.onnx")


@pytest.fixture(scope="session")
def input_size() -> tuple[int, int]:
    """(height, width) of the tiny regressor's input."""
    return INPUT_SIZE
