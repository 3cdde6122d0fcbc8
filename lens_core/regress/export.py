"""Export a trained CoordiNet as a self-describing model: ONNX (for ONNX Runtime, no torch) or TorchScript.

    export_onnx("out/regress", "regressor.onnx")            # or export_torchscript(..., "regressor.pt")
    localizer = TorchLocalizer.from_checkpoint("out/regress")  # the same graph, run by torch

The exported graph is `LocalizerModule`: CoordiNet (ImageNet normalisation inside) plus the undoing
of the regressor's pose normalisation, so it answers in the training scene's frame and metres; the
inputs, outputs and metadata are described in lens_core.localizer.

Resizing happens outside the graph. Training resizes with torch's F.interpolate(bilinear,
antialias=True); the torch-free path (lens_core.localizer.resize_image: PIL bilinear, which widens
its filter when shrinking, on each float32 channel) gives the same pixels to float rounding: at most
3e-7 (80x60, 320x240) and 2e-6 (48x32) on pixel values in [0, 1] for 640x480 7-Scenes frames
(tests/regress/test_regress_export.py checks it). Resizing 8-bit RGB with PIL instead rounds the
result to 1/255, up to 2e-3 more.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from lens_core import __version__
from lens_core.cameras import SceneNormalization
from lens_core.localizer import (
    COVARIANCE_LAYOUT,
    COVARIANCE_NOTE,
    INPUT_NAME,
    METADATA_KEY,
    MODEL_FORMAT,
    MODEL_FORMAT_VERSION,
    OUTPUT_NAMES,
    TORCHSCRIPT_METADATA_FILE,
    ModelMetadata,
)
from lens_core.regress.checkpoint import RegressCheckpoint, load_regressor, read_checkpoint
from lens_core.regress.data import image_to_tensor
from lens_core.regress.errors import RegressError
from lens_core.regress.model import IMAGENET_MEAN, IMAGENET_STD, CoordiNet

EXPORT_FORMATS = ("onnx", "torchscript")
ONNX_RELATIVE_TOLERANCE = 1e-3
"""Largest difference between ONNX Runtime and torch accepted by the check after export, relative to the
largest finite magnitude of each output (float32 kernels that sum in another order differ by about 1e-6
relative per layer; a barely trained network can amplify that)."""


class LocalizerModule(nn.Module):
    """Images (N, 3, H, W) in [0, 1] -> position (N, 3), quaternion (N, 4), covariance (N, 6, 6).

    position = (x_n / scale + centre) * metres_per_unit, with x_n CoordiNet's normalised centre; the
    translation variances scale by (metres_per_unit / scale)^2 (the Jacobian of that map, squared);
    the rotation block is PosePrediction.covariance_diagonal's, radians^2 (see COVARIANCE_NOTE).
    """

    def __init__(self, model: CoordiNet, normalization: SceneNormalization) -> None:
        super().__init__()
        self.model = model
        metres = 1.0 if normalization.metric_scale is None else normalization.metric_scale
        self.register_buffer("centre", torch.tensor(normalization.centre, dtype=torch.float32) * metres)
        self.register_buffer("metres_per_normalized_unit", torch.tensor(metres / normalization.scale))
        jacobian = torch.tensor([metres / normalization.scale] * 3 + [1.0] * 3)  # (6,)
        self.register_buffer("variance_scale", jacobian**2)
        self.register_buffer("eye", torch.eye(6))

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        prediction = self.model(image)
        position = prediction.translation * self.metres_per_normalized_unit + self.centre  # (N, 3)
        diagonal = prediction.covariance_diagonal() * self.variance_scale  # (N, 6)
        covariance = diagonal[:, :, None] * self.eye  # (N, 6, 6) diagonal
        return position, prediction.quaternion, covariance


def model_metadata(checkpoint: RegressCheckpoint, scene_id: str | None = None,
                   metrics: dict[str, Any] | None = None) -> dict[str, Any]:
    """The "lens" metadata of the exported model (lens_core.localizer.ModelMetadata reads it)."""
    config = checkpoint.config.model
    normalization = checkpoint.normalization
    return {
        "format": MODEL_FORMAT,
        "format_version": MODEL_FORMAT_VERSION,
        "input_name": INPUT_NAME,
        "input_height": config.image_height,
        "input_width": config.image_width,
        "input_layout": "NCHW",
        "input_channels": "RGB",
        "input_range": [0, 1],
        "input_dtype": "float32",
        "resize": "bilinear-antialias",
        "normalization": {"mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD), "in_graph": True},
        "scene_normalization": {**normalization.to_dict(), "in_graph": True},
        "outputs": {
            "position": "(N, 3) camera centre in the scene's frame",
            "quaternion": "(N, 4) camera-to-world rotation, w x y z, w >= 0, OpenCV camera axes",
            "covariance": "(N, 6, 6) " + COVARIANCE_NOTE,
        },
        "output_names": list(OUTPUT_NAMES),
        "position_unit": "m" if normalization.metric_scale is not None else "scene unit",
        "covariance_layout": list(COVARIANCE_LAYOUT),
        "camera_axes": "opencv",
        "scene_id": scene_id if scene_id is not None else (checkpoint.scene_name or None),
        "backbone": config.backbone,
        "epoch": checkpoint.epoch,
        "metrics": metrics if metrics is not None else checkpoint.evaluation,
        "lens_version": __version__,
    }


def localizer_module(checkpoint_path: str | Path) -> tuple[LocalizerModule, RegressCheckpoint]:
    """The export graph of a checkpoint, in eval mode on the CPU, and the checkpoint's metadata."""
    checkpoint = read_checkpoint(checkpoint_path)
    regressor = load_regressor(checkpoint.folder, "cpu")
    return LocalizerModule(regressor.model, checkpoint.normalization).eval(), checkpoint


def _example_images(checkpoint: RegressCheckpoint) -> torch.Tensor:
    """(2, 3, H, W) smooth colour ramps in [0.2, 0.8]: image-like inputs for tracing and the export check (random
    noise drives a barely trained network to overflowing variances, where no two runtimes agree)."""
    height, width = checkpoint.config.model.image_size
    ys = torch.linspace(0.2, 0.8, height)[:, None].expand(height, width)  # (H, W)
    xs = torch.linspace(0.2, 0.8, width)[None, :].expand(height, width)  # (H, W)
    ramp = torch.stack([ys, xs, (ys + xs) / 2])  # (3, H, W)
    return torch.stack([ramp, ramp.flip(-1)])


def export_onnx(checkpoint_path: str | Path, out: str | Path, scene_id: str | None = None,
                metrics: dict[str, Any] | None = None) -> Path:
    """Write the checkpoint as one self-contained ONNX file at `out` (a dynamic batch dimension, metadata under
    "lens"), check that ONNX Runtime reproduces torch to ONNX_RELATIVE_TOLERANCE on an image-like batch, and
    return the path. The file appears whole or not at all.

    The graph is traced by torch.onnx's TorchScript-based exporter (`dynamo=False`). For this network it gives
    the same graph cost as the torch.export-based one (ONNX Runtime, one core, 80x60: 4.29 ms against 4.34 ms
    of CPU per image) and exports in 0.8 s instead of 25 s, which every farm training job pays."""
    import onnx

    module, checkpoint = localizer_module(checkpoint_path)
    metadata = model_metadata(checkpoint, scene_id, metrics)
    example = _example_images(checkpoint)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")  # the exporter's deprecation chatter
            torch.onnx.export(module, (example,), str(tmp), input_names=[INPUT_NAME],
                              output_names=list(OUTPUT_NAMES), dynamic_axes={INPUT_NAME: {0: "batch"}},
                              dynamo=False)
        graph = onnx.load(str(tmp))
        graph.metadata_props.add(key=METADATA_KEY, value=json.dumps(metadata))
        graph.doc_string = f"LENS CoordiNet pose regressor ({checkpoint.config.model.backbone})"
        onnx.save(graph, str(tmp))
        _check_onnx(tmp, module, example)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return out


def _check_onnx(path: Path, module: LocalizerModule, example: torch.Tensor) -> None:
    from lens_core.localizer import OnnxLocalizer

    images = torch.cat([example, example[:1].flip(-1)])  # another batch size than the export's
    with torch.inference_mode():
        expected = [t.numpy() for t in module(images)]
    got = OnnxLocalizer(path).run(images.numpy())
    worst = 0.0
    for a, b in zip(got, expected, strict=True):
        finite = np.isfinite(b)
        if not np.array_equal(finite, np.isfinite(a)):
            raise RegressError(path, "ONNX Runtime and torch disagree on which outputs are finite")
        scale = max(float(np.abs(b[finite]).max(initial=0.0)), 1e-6)
        worst = max(worst, float(np.abs(a[finite] - b[finite]).max(initial=0.0)) / scale)
    if not worst <= ONNX_RELATIVE_TOLERANCE:
        raise RegressError(path, f"ONNX Runtime differs from torch by {worst:.3g} of the output's magnitude "
                                 f"(> {ONNX_RELATIVE_TOLERANCE})")


def export_torchscript(checkpoint_path: str | Path, out: str | Path, scene_id: str | None = None,
                       metrics: dict[str, Any] | None = None) -> Path:
    """Write the checkpoint as a traced TorchScript file with the same inputs, outputs and metadata (the
    extra file "lens.json"); returns the path."""
    module, checkpoint = localizer_module(checkpoint_path)
    metadata = model_metadata(checkpoint, scene_id, metrics)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TorchScript's deprecation and tracer warnings
        traced = torch.jit.trace(module, (_example_images(checkpoint),), check_trace=False)
        try:
            torch.jit.save(traced, str(tmp), _extra_files={TORCHSCRIPT_METADATA_FILE: json.dumps(metadata)})
            os.replace(tmp, out)
        finally:
            tmp.unlink(missing_ok=True)
    return out


def export_model(checkpoint_path: str | Path, out: str | Path, format: str, scene_id: str | None = None,
                 metrics: dict[str, Any] | None = None) -> Path:
    """`export_onnx` or `export_torchscript` by name."""
    if format == "onnx":
        return export_onnx(checkpoint_path, out, scene_id, metrics)
    if format == "torchscript":
        return export_torchscript(checkpoint_path, out, scene_id, metrics)
    raise ValueError(f"format: unknown export format {format!r}, expected one of {EXPORT_FORMATS}")


class TorchLocalizer:
    """A checkpoint run by torch through the export graph (LocalizerModule), resizing as training does."""

    def __init__(self, module: LocalizerModule, metadata: ModelMetadata) -> None:
        self.module = module
        self.metadata = metadata

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> TorchLocalizer:
        module, checkpoint = localizer_module(path)
        return cls(module, ModelMetadata.from_json(json.dumps(model_metadata(checkpoint)), checkpoint.folder))

    @property
    def input_size(self) -> tuple[int, int]:
        return self.metadata.input_size

    def prepare(self, image: np.ndarray, what: str = "image") -> np.ndarray:
        """(H, W, 3) -> float32 (3, height, width): torch bilinear with antialiasing, as in training."""
        return image_to_tensor(image, self.input_size, what).numpy()

    def run(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3, H, W) float32 -> position (N, 3), quaternion (N, 4), covariance (N, 6, 6)."""
        with torch.inference_mode():
            outputs = self.module(torch.from_numpy(np.ascontiguousarray(images, dtype=np.float32)))
        position, quaternion, covariance = (t.numpy() for t in outputs)
        return position, quaternion, covariance
