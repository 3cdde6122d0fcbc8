"""The exported CoordiNet regressor run by ONNX Runtime, torch-free, and the API's in-memory cache of them.

A farm job's regressor is `regressor_key(job_id, "regressor.onnx")` in the object store: input `image`
(N, 3, H, W) float32 RGB in [0, 1] (ImageNet normalisation inside the graph), outputs `position` (N, 3),
`quaternion` (N, 4, w first, camera-to-world, OpenCV axes) and `covariance` (N, 6, 6, ROS PoseWithCovariance
order x, y, z, rot x, rot y, rot z), in the scene's own frame and metres. The ONNX metadata key `lens` holds a
JSON object that says the input size (`lens_core.regress.export` writes it).
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import onnxruntime

from lens_core.cameras import make_pose, quaternion_to_matrix

METADATA_KEY = "lens"
MODEL_FORMAT = "lens-regressor"
SUPPORTED_FORMAT_VERSIONS = (1,)
OUTPUTS = ("position", "quaternion", "covariance")
MODEL_FILE = "regressor.onnx"
"""The exported model's name under a job's `regressor/` folder."""


class ModelUnusable(RuntimeError):
    """A stored model that is not a LENS regressor this API can run (wrong format, version or outputs)."""


@dataclass(frozen=True)
class ModelInfo:
    """What the model's `lens` metadata says about it."""

    input_name: str
    """Name of the image input."""
    input_height: int
    """H of the (N, 3, H, W) input."""
    input_width: int
    """W of the (N, 3, H, W) input."""
    format_version: int
    """Version of the export format."""
    mean: tuple[float, float, float] | None
    """ImageNet mean to subtract here; None when the graph normalises (`normalization.in_graph`)."""
    std: tuple[float, float, float] | None
    """ImageNet std to divide by here; None when the graph normalises."""
    scene_id: str | None
    """The training scene's id, when known."""
    backbone: str | None
    """CoordiNet backbone, e.g. efficientnet_b0."""
    lens_version: str | None
    """Version of the code that exported it."""
    metrics: dict[str, Any] | None
    """Test-split metrics at export time."""


def parse_metadata(text: str | None) -> ModelInfo:
    """The `lens` metadata JSON of an exported model; ModelUnusable naming what is missing or wrong."""
    if text is None:
        raise ModelUnusable(f"the model has no `{METADATA_KEY}` metadata: export it with `lens regress export`")
    try:
        meta = json.loads(text)
    except ValueError as exc:
        raise ModelUnusable(f"`{METADATA_KEY}` metadata is not JSON: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != MODEL_FORMAT:
        raise ModelUnusable(f"`{METADATA_KEY}` metadata: format is not {MODEL_FORMAT!r}")
    if meta.get("format_version") not in SUPPORTED_FORMAT_VERSIONS:
        version = meta.get("format_version")
        raise ModelUnusable(f"format_version {version!r}; this API reads {SUPPORTED_FORMAT_VERSIONS}")
    height, width = meta.get("input_height"), meta.get("input_width")
    if not (isinstance(height, int) and isinstance(width, int) and height > 0 and width > 0):
        raise ModelUnusable(f"input size {height!r} x {width!r} is not two positive integers")
    normalization = meta.get("normalization") or {}
    in_graph = bool(normalization.get("in_graph", True))
    mean, std = normalization.get("mean"), normalization.get("std")
    if not in_graph and not (isinstance(mean, list) and isinstance(std, list) and len(mean) == len(std) == 3):
        raise ModelUnusable("normalization is outside the graph but its mean / std are not 3 numbers each")
    return ModelInfo(
        input_name=str(meta.get("input_name", "image")),
        input_height=height,
        input_width=width,
        format_version=int(meta["format_version"]),
        mean=None if in_graph else tuple(float(v) for v in mean),
        std=None if in_graph else tuple(float(v) for v in std),
        scene_id=meta.get("scene_id"),
        backbone=meta.get("backbone"),
        lens_version=meta.get("lens_version"),
        metrics=meta.get("metrics") if isinstance(meta.get("metrics"), dict) else None,
    )


@dataclass(frozen=True, eq=False)
class Poses:
    """The model's answer for a batch of N images."""

    position: np.ndarray
    """(N, 3) camera centres, scene frame, metres."""
    quaternion: np.ndarray
    """(N, 4) camera-to-world rotations, w first, w >= 0."""
    covariance: np.ndarray
    """(N, 6, 6) PoseWithCovariance order (x, y, z, rot x, rot y, rot z); m^2 and rad^2."""


class Regressor:
    """One exported regressor in an ONNX Runtime session (thread-safe: `run` may be called concurrently)."""

    def __init__(self, model: bytes, threads: int) -> None:
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
        options.log_severity_level = 3  # errors only
        try:
            self.session = onnxruntime.InferenceSession(model, sess_options=options,
                                                        providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 (onnxruntime raises its own untyped errors for bad graphs)
            raise ModelUnusable(f"ONNX Runtime cannot load the model: {exc}") from None
        self.info = parse_metadata(self.session.get_modelmeta().custom_metadata_map.get(METADATA_KEY))
        inputs = {node.name: node for node in self.session.get_inputs()}
        image = inputs.get(self.info.input_name)
        if image is None:
            raise ModelUnusable(f"the model has no input {self.info.input_name!r} (it has {sorted(inputs)})")
        if list(image.shape[1:]) != [3, self.info.input_height, self.info.input_width]:
            raise ModelUnusable(f"input shape {image.shape} does not match the metadata's "
                                f"(N, 3, {self.info.input_height}, {self.info.input_width})")
        names = {node.name for node in self.session.get_outputs()}
        missing = [name for name in OUTPUTS if name not in names]
        if missing:
            raise ModelUnusable(f"the model lacks the outputs {missing}")

    def run(self, batch: np.ndarray) -> Poses:
        """(N, 3, H, W) float32 in [0, 1] -> the N poses and covariances."""
        if self.info.mean is not None and self.info.std is not None:
            mean = np.asarray(self.info.mean, dtype=np.float32)[None, :, None, None]
            std = np.asarray(self.info.std, dtype=np.float32)[None, :, None, None]
            batch = (batch - mean) / std
        position, quaternion, covariance = self.session.run(
            list(OUTPUTS), {self.info.input_name: np.ascontiguousarray(batch, dtype=np.float32)})
        n = len(batch)
        if position.shape != (n, 3) or quaternion.shape != (n, 4) or covariance.shape != (n, 6, 6):
            raise ModelUnusable(f"outputs of shapes {position.shape}, {quaternion.shape}, {covariance.shape}; "
                                f"expected ({n}, 3), ({n}, 4), ({n}, 6, 6)")
        return Poses(position=position.astype(np.float64), quaternion=quaternion.astype(np.float64),
                     covariance=covariance.astype(np.float64))


def camera_to_world(position: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(3,) centre and (4,) w-first quaternion -> (4, 4) camera-to-world matrix."""
    return make_pose(quaternion_to_matrix(np.asarray(quaternion, dtype=np.float64)), position)


class RegressorCache:
    """Loaded regressors by job id, at most `capacity`, the least recently used dropped first. Thread-safe; a
    model is loaded once even when several requests ask for it at the same moment (they wait for that load)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._models: OrderedDict[str, Regressor] = OrderedDict()
        self._lock = threading.Lock()
        self._loading: dict[str, threading.Lock] = {}

    def get(self, job_id: str, load: Callable[[], Regressor]) -> Regressor:
        """The cached regressor of `job_id`, else `load()` (whose errors pass through and are not cached)."""
        with self._lock:
            model = self._models.get(job_id)
            if model is not None:
                self._models.move_to_end(job_id)
                return model
            loading = self._loading.setdefault(job_id, threading.Lock())
        with loading:
            with self._lock:
                model = self._models.get(job_id)
            if model is None:
                try:
                    model = load()
                    self._put(job_id, model)
                finally:
                    with self._lock:
                        self._loading.pop(job_id, None)
        return model

    def _put(self, job_id: str, model: Regressor) -> None:
        with self._lock:
            self._models[job_id] = model
            self._models.move_to_end(job_id)
            while len(self._models) > self.capacity:
                self._models.popitem(last=False)

    def __len__(self) -> int:
        with self._lock:
            return len(self._models)

    def __contains__(self, job_id: str) -> bool:
        with self._lock:
            return job_id in self._models
