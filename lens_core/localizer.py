"""Localizing images with an exported CoordiNet (`lens regress export`), without torch.

The exported model (format "lens-regressor", version 1; lens_core.regress.export writes it):
- input `image`: float32 (N, 3, H, W), RGB in [0, 1], N free, H and W the model's input size; the
  ImageNet normalisation runs inside the graph;
- outputs, in the training scene's own frame (origin and axes) and in metres (scene units when the
  scene has no metric scale; `position_unit` says which), the regressor's pose normalisation
  undone inside the graph:
  `position` (N, 3) camera centre; `quaternion` (N, 4) camera-to-world rotation, w first, w >= 0,
  OpenCV camera axes (x right, y down, z forward); `covariance` (N, 6, 6) in the ROS
  PoseWithCovariance layout (x, y, z, rot x, rot y, rot z), translation block in m^2, rotation
  block in rad^2 (see `COVARIANCE_NOTE`);
- metadata: ONNX metadata_props key "lens" (TorchScript: the extra file "lens.json"), a JSON object
  read by `ModelMetadata`.

Preprocessing outside the graph: every image is resized to (H, W), bilinear with antialiasing, as
training does (`resize_image` here uses PIL on float channels; it agrees with torch's
F.interpolate(bilinear, antialias=True) to 2e-6 per pixel value, see lens_core.regress.export).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from lens_core.cameras import make_pose, quaternion_to_matrix

MODEL_FORMAT = "lens-regressor"
MODEL_FORMAT_VERSION = 1
METADATA_KEY = "lens"
TORCHSCRIPT_METADATA_FILE = "lens.json"
INPUT_NAME = "image"
OUTPUT_NAMES = ("position", "quaternion", "covariance")
COVARIANCE_LAYOUT = ("x", "y", "z", "rot_x", "rot_y", "rot_z")
COVARIANCE_NOTE = (
    "ROS PoseWithCovariance order (x, y, z, rot x, rot y, rot z). Translation: the regressor's per-axis "
    "variances sigma_t^2, times (metric_scale / scale)^2 to go from its normalised units to metres. Rotation: "
    "the regressor fits sigma_R^2 to the expected rotation angle (radians); an isotropic axis-angle error "
    "r ~ N(0, v I3) has E|r| = 2 sqrt(2 v / pi), so rot x, rot y and rot z each get v = pi (sigma_R^2)^2 / 8 "
    "rad^2, with no correlation (isotropic, so the same about world or camera axes). Block-diagonal."
)
ASPECT_TOLERANCE = 0.01
"""Relative difference of width / height above which a resize warns that the image is stretched."""


class LocalizerError(ValueError):
    """Bad input to the localizer (a model file, an image); names it and the problem."""

    def __init__(self, where: str | Path, problem: str) -> None:
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")


@dataclass(frozen=True)
class ModelMetadata:
    """The "lens" metadata of an exported regressor."""

    input_height: int
    """Rows of the network input."""
    input_width: int
    """Columns of the network input."""
    mean: tuple[float, float, float]
    """ImageNet channel means, applied inside the graph."""
    std: tuple[float, float, float]
    """ImageNet channel standard deviations, applied inside the graph."""
    scene_normalization: dict[str, Any]
    """The regressor's pose normalisation (centre, scale, metric_scale), undone inside the graph."""
    position_unit: str
    """"m" when the training scene is metric, else "scene unit"."""
    scene_id: str | None
    """The training scene (farm scene id, or the scene's name for a local checkpoint)."""
    backbone: str
    """torchvision feature extractor of the CoordiNet."""
    metrics: dict[str, Any] | None
    """The checkpoint's last evaluation (split, frames, median errors), if any."""
    lens_version: str
    """lens_core version that exported it."""
    raw: dict[str, Any] = field(default_factory=dict, compare=False)
    """The whole JSON object, as read."""

    @property
    def input_size(self) -> tuple[int, int]:
        """(height, width) of the network input."""
        return self.input_height, self.input_width

    @classmethod
    def from_json(cls, text: str, where: str | Path) -> ModelMetadata:
        """Parse and check the metadata JSON; LocalizerError naming `where` and the field otherwise."""
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise LocalizerError(where, f"metadata {METADATA_KEY!r} is not JSON: {exc}") from None
        if not isinstance(data, dict) or data.get("format") != MODEL_FORMAT:
            raise LocalizerError(where, f"not an exported LENS regressor (metadata format is not {MODEL_FORMAT!r})")
        if data.get("format_version") != MODEL_FORMAT_VERSION:
            raise LocalizerError(where, f"metadata format_version {data.get('format_version')!r} is not supported "
                                        f"(expected {MODEL_FORMAT_VERSION})")
        try:
            normalization = data["normalization"]
            return cls(
                input_height=_positive_int(data["input_height"], "input_height"),
                input_width=_positive_int(data["input_width"], "input_width"),
                mean=tuple(float(v) for v in normalization["mean"]),
                std=tuple(float(v) for v in normalization["std"]),
                scene_normalization=dict(data["scene_normalization"]),
                position_unit=str(data["position_unit"]),
                scene_id=None if data.get("scene_id") is None else str(data["scene_id"]),
                backbone=str(data["backbone"]),
                metrics=data.get("metrics"),
                lens_version=str(data.get("lens_version", "")),
                raw=data,
            )
        except KeyError as exc:
            raise LocalizerError(where, f"metadata: missing field {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:
            raise LocalizerError(where, f"metadata: {exc}") from None


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return value


def aspect_warning(height: int, width: int, size: tuple[int, int]) -> str | None:
    """A warning when an (height, width) image would be stretched to the input `size`, else None."""
    aspect, model_aspect = width / height, size[1] / size[0]
    if abs(aspect / model_aspect - 1) <= ASPECT_TOLERANCE:
        return None
    return (f"image is {width}x{height} (aspect {aspect:.3f}) but the model takes {size[1]}x{size[0]} "
            f"(aspect {model_aspect:.3f}): it is resized without cropping, so the picture is stretched")


def as_rgb_array(image: np.ndarray, what: str) -> np.ndarray:
    """(H, W, 3) uint8 or float in [0, 1] -> float32 (H, W, 3) in [0, 1]; LocalizerError naming `what`."""
    array = np.asarray(image)
    if array.ndim != 3 or array.shape[-1] != 3:
        raise LocalizerError(what, f"expected an (H, W, 3) RGB image, got shape {array.shape}")
    if array.dtype == np.uint8:
        return array.astype(np.float32) / 255.0
    return np.clip(array.astype(np.float32), 0.0, 1.0)


def resize_image(image: np.ndarray, size: tuple[int, int], what: str = "image") -> np.ndarray:
    """(H, W, 3) RGB -> float32 (3, height, width) in [0, 1]: PIL bilinear on each float channel
    (PIL's bilinear filter widens with the downscale factor, i.e. it antialiases, like training)."""
    array = as_rgb_array(image, what)
    height, width = size
    if array.shape[:2] == (height, width):
        return np.ascontiguousarray(array.transpose(2, 0, 1))
    channels = [np.asarray(Image.fromarray(np.ascontiguousarray(array[..., c]))
                           .resize((width, height), Image.Resampling.BILINEAR)) for c in range(3)]
    return np.clip(np.stack(channels), 0.0, 1.0).astype(np.float32)  # (3, height, width)


def read_image(path: str | Path) -> np.ndarray:
    """An image file as float32 (H, W, 3) RGB in [0, 1] (alpha over white, grey expanded to RGB);
    LocalizerError naming the file when it is missing or not an image."""
    path = Path(path)
    if not path.exists():
        raise LocalizerError(path, "no such file")
    if not path.is_file():
        raise LocalizerError(path, "not a file")
    try:
        with Image.open(path) as img:
            img.load()
            if img.mode in ("RGBA", "LA") or (img.mode == "P" and "transparency" in img.info):
                rgba = np.asarray(img.convert("RGBA"), dtype=np.float32) / 255.0
                return rgba[..., :3] * rgba[..., 3:] + (1.0 - rgba[..., 3:])
            return np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0
    except (OSError, ValueError, Image.DecompressionBombError) as exc:
        raise LocalizerError(path, f"not a readable image: {exc}") from None


@dataclass(frozen=True, eq=False)
class Localization:
    """The estimated pose of one image, in the training scene's frame."""

    name: str
    """The image (its path, or the name it was sent under)."""
    position: np.ndarray
    """(3,) camera centre, metres (scene units for a non-metric scene)."""
    quaternion_wxyz: np.ndarray
    """(4,) camera-to-world rotation, w first, w >= 0, OpenCV camera axes."""
    covariance: np.ndarray
    """(6, 6) ROS PoseWithCovariance covariance (x, y, z, rot x, rot y, rot z)."""
    seconds: float
    """Wall time of preprocessing and inference for this image."""
    warnings: tuple[str, ...] = ()
    """Problems worth telling (e.g. a stretched aspect ratio)."""

    @property
    def quaternion_xyzw(self) -> np.ndarray:
        """(4,) the same rotation, x y z w (ROS, scipy)."""
        return np.roll(self.quaternion_wxyz, -1)

    @property
    def camera_to_world(self) -> np.ndarray:
        """(4, 4) camera-to-world, OpenCV axes."""
        rotation = quaternion_to_matrix(np.asarray(self.quaternion_wxyz, dtype=np.float64))
        return make_pose(rotation, np.asarray(self.position, dtype=np.float64))

    def to_dict(self) -> dict[str, Any]:
        """The answer of `lens localize --json` and of the HTTP route for one image."""
        return {
            "name": self.name,
            "position": [float(v) for v in self.position],
            "quaternion_wxyz": [float(v) for v in self.quaternion_wxyz],
            "quaternion_xyzw": [float(v) for v in self.quaternion_xyzw],
            "camera_to_world": self.camera_to_world.tolist(),
            "covariance": np.asarray(self.covariance, dtype=np.float64).tolist(),
            "seconds": float(self.seconds),
            "warnings": list(self.warnings),
        }


class OnnxLocalizer:
    """An exported regressor run by ONNX Runtime on the CPU (no torch)."""

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        import onnxruntime

        self.path = Path(path)
        if not self.path.is_file():
            raise LocalizerError(self.path, "no such file")
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        try:
            self.session = onnxruntime.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors for unreadable models
            raise LocalizerError(self.path, f"not a readable ONNX model: {str(exc).splitlines()[0]}") from None
        text = self.session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if text is None:
            raise LocalizerError(self.path, f"not an exported LENS regressor (no {METADATA_KEY!r} metadata)")
        self.metadata = ModelMetadata.from_json(text, self.path)
        names = [o.name for o in self.session.get_outputs()]
        if tuple(names) != OUTPUT_NAMES or [i.name for i in self.session.get_inputs()] != [INPUT_NAME]:
            raise LocalizerError(self.path, f"expected input {INPUT_NAME!r} and outputs {list(OUTPUT_NAMES)}, "
                                            f"got {[i.name for i in self.session.get_inputs()]} and {names}")

    @property
    def input_size(self) -> tuple[int, int]:
        return self.metadata.input_size

    def prepare(self, image: np.ndarray, what: str = "image") -> np.ndarray:
        """(H, W, 3) -> float32 (3, height, width) at the input size (PIL, torch-free)."""
        return resize_image(image, self.input_size, what)

    def run(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3, H, W) float32 -> position (N, 3), quaternion (N, 4), covariance (N, 6, 6)."""
        position, quaternion, covariance = self.session.run(
            list(OUTPUT_NAMES), {INPUT_NAME: np.ascontiguousarray(images, dtype=np.float32)})
        return position, quaternion, covariance


def localize_one(runner: Any, image: np.ndarray, name: str) -> Localization:
    """Pose of one (H, W, 3) image with a runner (OnnxLocalizer, or lens_core.regress.export.TorchLocalizer):
    resized to the input size (with a warning when stretched), then one forward pass; timed."""
    start = time.perf_counter()
    warning = aspect_warning(image.shape[0], image.shape[1], runner.input_size)
    batch = runner.prepare(image, name)[None]  # (1, 3, H, W)
    position, quaternion, covariance = runner.run(batch)
    seconds = time.perf_counter() - start
    return Localization(name, position[0], quaternion[0], covariance[0], seconds,
                        () if warning is None else (warning,))
