"""The exported CoordiNet regressor run by ONNX Runtime, torch-free, and the API's in-memory cache of them.

A farm job's regressor is `regressor_key(job_id, "regressor.onnx")` in the object store, the format of
`lens_core.localizer` (which this reads the metadata with): input `image` (N, 3, H, W) float32 RGB in [0, 1]
(ImageNet normalisation inside the graph), outputs `position` (N, 3), `quaternion` (N, 4, w first,
camera-to-world, OpenCV axes) and `covariance` (N, 6, 6, ROS PoseWithCovariance order x, y, z, rot x, rot y,
rot z), in the scene's own frame and metres. The model arrives as bytes from the object store, so the session is
made here rather than by `lens_core.localizer.OnnxLocalizer` (which opens a file).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import onnxruntime

from lens_core.cameras import make_pose, quaternion_to_matrix
from lens_core.localizer import INPUT_NAME, METADATA_KEY, OUTPUT_NAMES, LocalizerError, ModelMetadata

MODEL_FILE = "regressor.onnx"
"""The exported model's name under a job's `regressor/` folder."""


class ModelUnusable(RuntimeError):
    """A stored model that is not a LENS regressor this API can run (wrong format, version or outputs)."""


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
        text = self.session.get_modelmeta().custom_metadata_map.get(METADATA_KEY)
        if text is None:
            raise ModelUnusable(f"no {METADATA_KEY!r} metadata: not an exported LENS regressor")
        try:
            self.info = ModelMetadata.from_json(text, "model")
        except LocalizerError as exc:
            raise ModelUnusable(exc.problem) from None
        inputs = {node.name: node for node in self.session.get_inputs()}
        image = inputs.get(INPUT_NAME)
        if image is None:
            raise ModelUnusable(f"the model has no input {INPUT_NAME!r} (it has {sorted(inputs)})")
        if list(image.shape[1:]) != [3, self.info.input_height, self.info.input_width]:
            raise ModelUnusable(f"input shape {image.shape} does not match the metadata's "
                                f"(N, 3, {self.info.input_height}, {self.info.input_width})")
        names = {node.name for node in self.session.get_outputs()}
        missing = [name for name in OUTPUT_NAMES if name not in names]
        if missing:
            raise ModelUnusable(f"the model lacks the outputs {missing}")

    def run(self, batch: np.ndarray) -> Poses:
        """(N, 3, H, W) float32 in [0, 1] -> the N poses and covariances."""
        position, quaternion, covariance = self.session.run(
            list(OUTPUT_NAMES), {INPUT_NAME: np.ascontiguousarray(batch, dtype=np.float32)})
        n = len(batch)
        if position.shape != (n, 3) or quaternion.shape != (n, 4) or covariance.shape != (n, 6, 6):
            raise ModelUnusable(f"outputs of shapes {position.shape}, {quaternion.shape}, {covariance.shape}; "
                                f"expected ({n}, 3), ({n}, 4), ({n}, 6, 6)")
        return Poses(position=position.astype(np.float64), quaternion=quaternion.astype(np.float64),
                     covariance=covariance.astype(np.float64))


def camera_to_world(position: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(..., 3) centres and (..., 4) w-first quaternions -> (..., 4, 4) camera-to-world matrices."""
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
