"""The pose-query file: which views the render jobs make (shared by lens_core/lens and lens_core/nerf).

Frames are camera-to-world in SCENE coordinates (the frame of `Scene.poses`), OpenCV
camera axes; the NeRF converts to its own normalised frame. Layout (version 1):

    {"format": "lens-pose-query", "version": 1, "scene_name": "...", "metric_scale": 1.0,
     "seed": 0,
     "frames": [{"name": "virtual/000000.png",
                 "c2w": [[r00, r01, r02, tx], [..], [..], [0, 0, 0, 1]],
                 "intrinsics": {"width": 160, "height": 120, "fx": .., "fy": .., "cx": .., "cy": ..},
                 "appearance": {"ids": [3, 17], "weights": [0.3, 0.7]}}]}

Each view's appearance is a convex mix of training appearance embeddings: the renderer
uses sum_k w_k * embedding_a[id_k]. LENS sec. 3.4 interpolates two random training
appearances with weights (w, 1 - w), w ~ U[0, 1]; a single id is {"ids": [k], "weights": [1.0]}.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lens_core.cameras import Intrinsics, check_poses

POSE_QUERY_FORMAT = "lens-pose-query"
POSE_QUERY_VERSION = 1
WEIGHT_TOLERANCE = 1e-6
"""How far appearance weights may sum from 1."""


class PoseQueryError(ValueError):
    """A pose query is malformed; the message names the file, the field and the frame index."""


@dataclass(frozen=True)
class AppearanceSpec:
    """A convex combination of training appearance embeddings."""

    ids: tuple[int, ...]
    """Training appearance ids (values of `Scene.appearance_ids`)."""
    weights: tuple[float, ...]
    """Convex weights, one per id, summing to 1."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "ids", tuple(int(i) for i in self.ids))
        object.__setattr__(self, "weights", tuple(float(w) for w in self.weights))
        if not self.ids:
            raise PoseQueryError("appearance.ids: must not be empty")
        if len(self.weights) != len(self.ids):
            raise PoseQueryError(f"appearance.weights: {len(self.weights)} weights for {len(self.ids)} ids")
        if min(self.ids) < 0:
            raise PoseQueryError(f"appearance.ids: must be >= 0, got {list(self.ids)}")
        if not all(math.isfinite(w) and w >= 0 for w in self.weights):
            raise PoseQueryError(f"appearance.weights: must be finite and >= 0, got {list(self.weights)}")
        if abs(sum(self.weights) - 1.0) > WEIGHT_TOLERANCE:
            raise PoseQueryError(
                f"appearance.weights: must sum to 1, got {list(self.weights)} (sum {sum(self.weights)})"
            )

    @classmethod
    def single(cls, appearance_id: int) -> AppearanceSpec:
        """One training appearance, weight 1."""
        return cls((appearance_id,), (1.0,))

    def to_dict(self) -> dict:
        return {"ids": list(self.ids), "weights": list(self.weights)}


@dataclass(frozen=True, eq=False)
class PoseQuery:
    """Views to render: one pose, camera and appearance each."""

    scene_name: str
    """The scene the poses belong to."""
    names: tuple[str, ...]
    """Output image name per view, e.g. "virtual/000000.png"."""
    poses: np.ndarray
    """(N, 4, 4) float64 camera-to-world, OpenCV axes, scene coordinates."""
    intrinsics: tuple[Intrinsics, ...]
    """Camera per view."""
    appearance: tuple[AppearanceSpec, ...]
    """Appearance per view."""
    metric_scale: float | None
    """Metres per scene unit, or None when unknown."""
    seed: int
    """Seed the views were drawn with."""

    def __post_init__(self) -> None:
        try:
            poses = check_poses(self.poses, "poses")
        except ValueError as exc:
            raise PoseQueryError(str(exc)) from None
        object.__setattr__(self, "poses", poses)
        for name in ("names", "intrinsics", "appearance"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
            if len(getattr(self, name)) != len(poses):
                raise PoseQueryError(f"{name}: {len(getattr(self, name))} entries for {len(poses)} poses")
        for index, name in enumerate(self.names):
            if not isinstance(name, str) or not name or name != name.strip() or len(name.split()) != 1:
                raise PoseQueryError(f"names[{index}]: {name!r} is empty or has whitespace")
        if len(set(self.names)) != len(self.names):
            raise PoseQueryError("names: image names must be unique")
        if self.metric_scale is not None and not (math.isfinite(self.metric_scale) and self.metric_scale > 0):
            raise PoseQueryError(f"metric_scale: must be positive or null, got {self.metric_scale!r}")

    def __len__(self) -> int:
        return self.poses.shape[0]

    def to_dict(self) -> dict:
        frames = [
            {
                "name": name,
                "c2w": pose.tolist(),
                "intrinsics": intrinsics.to_dict(),
                "appearance": appearance.to_dict(),
            }
            for name, pose, intrinsics, appearance in zip(self.names, self.poses, self.intrinsics, self.appearance,
                                                          strict=True)
        ]
        return {
            "format": POSE_QUERY_FORMAT,
            "version": POSE_QUERY_VERSION,
            "scene_name": self.scene_name,
            "metric_scale": self.metric_scale,
            "seed": self.seed,
            "frames": frames,
        }

    def save(self, path: str | Path) -> None:
        """Write the JSON file (and nothing else)."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> PoseQuery:
        """Read and validate a pose-query file; errors read `FILE: FIELD: PROBLEM`, naming the frame index."""
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise PoseQueryError(f"{path}: cannot read pose query ({exc})") from None
        try:
            return cls.from_dict(data)
        except PoseQueryError as exc:
            raise PoseQueryError(f"{path}: {exc}") from None

    @classmethod
    def from_dict(cls, data: object) -> PoseQuery:
        """Validate a parsed pose-query document."""
        if not isinstance(data, dict):
            raise PoseQueryError("expected a JSON object at the top level")
        if data.get("format") != POSE_QUERY_FORMAT:
            raise PoseQueryError(f"format: expected {POSE_QUERY_FORMAT!r}, got {data.get('format')!r}")
        if data.get("version") != POSE_QUERY_VERSION:
            raise PoseQueryError(f"version: expected {POSE_QUERY_VERSION}, got {data.get('version')!r}")
        for key in ("scene_name", "seed", "frames"):
            if key not in data:
                raise PoseQueryError(f"{key}: missing")
        if not isinstance(data["scene_name"], str):
            raise PoseQueryError(f"scene_name: expected a string, got {data['scene_name']!r}")
        seed = data["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise PoseQueryError(f"seed: expected an integer, got {seed!r}")
        metric_scale = data.get("metric_scale")
        if metric_scale is not None and (isinstance(metric_scale, bool) or not isinstance(metric_scale, int | float)):
            raise PoseQueryError(f"metric_scale: expected a number or null, got {metric_scale!r}")
        frames = data["frames"]
        if not isinstance(frames, list) or not frames:
            raise PoseQueryError("frames: expected a non-empty list")
        parsed = [_parse_frame(frame, index) for index, frame in enumerate(frames)]
        return cls(
            scene_name=data["scene_name"],
            names=tuple(p[0] for p in parsed),
            poses=np.stack([p[1] for p in parsed]),
            intrinsics=tuple(p[2] for p in parsed),
            appearance=tuple(p[3] for p in parsed),
            metric_scale=None if metric_scale is None else float(metric_scale),
            seed=seed,
        )


def _parse_frame(frame: object, index: int) -> tuple[str, np.ndarray, Intrinsics, AppearanceSpec]:
    where = f"frames[{index}]"
    if not isinstance(frame, dict):
        raise PoseQueryError(f"{where}: expected an object")
    for key in ("name", "c2w", "intrinsics", "appearance"):
        if key not in frame:
            raise PoseQueryError(f"{where}.{key}: missing")
    name = frame["name"]
    if not isinstance(name, str):
        raise PoseQueryError(f"{where}.name: expected a string, got {name!r}")
    try:
        c2w = np.asarray(frame["c2w"], dtype=np.float64)
    except (TypeError, ValueError):
        raise PoseQueryError(f"{where}.c2w: expected a 4x4 list of numbers") from None
    if c2w.shape != (4, 4):
        raise PoseQueryError(f"{where}.c2w: expected a 4x4 matrix, got shape {c2w.shape}")
    try:
        check_poses(c2w[None], "c2w")
    except ValueError as exc:
        raise PoseQueryError(f"{where}.c2w: {str(exc).split(': ', 1)[-1]}") from None
    try:
        intrinsics = Intrinsics.from_dict(frame["intrinsics"])
    except (KeyError, TypeError, ValueError) as exc:
        raise PoseQueryError(f"{where}.intrinsics: {exc}") from None
    appearance = frame["appearance"]
    if not isinstance(appearance, dict) or "ids" not in appearance or "weights" not in appearance:
        raise PoseQueryError(f"{where}.appearance: expected {{'ids': [...], 'weights': [...]}}")
    ids, weights = appearance["ids"], appearance["weights"]
    if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
        raise PoseQueryError(f"{where}.appearance.ids: expected a list of integers, got {ids!r}")
    numbers = isinstance(weights, list) and all(isinstance(w, int | float) and not isinstance(w, bool) for w in weights)
    if not numbers:
        raise PoseQueryError(f"{where}.appearance.weights: expected a list of numbers, got {weights!r}")
    try:
        spec = AppearanceSpec(tuple(ids), tuple(weights))
    except PoseQueryError as exc:
        raise PoseQueryError(f"{where}.{exc}") from None
    return name, c2w, intrinsics, spec


def appearance_plan(
    train_appearance_ids: Sequence[int] | np.ndarray,
    count: int,
    rng: np.random.Generator,
    fixed_id: int | None = None,
) -> tuple[AppearanceSpec, ...]:
    """One appearance per virtual view (LENS sec. 3.4).

    Random interpolation: two distinct training ids drawn uniformly, weights (w, 1 - w) with
    w ~ U[0, 1]. With a single distinct training id, that id. `fixed_id` gives every view
    that one id instead (it must be a training id).
    """
    ids = np.unique(np.asarray(train_appearance_ids, dtype=np.int64))
    if ids.size == 0:
        raise PoseQueryError("appearance: no training appearance ids")
    if fixed_id is not None:
        if fixed_id not in ids:
            raise PoseQueryError(f"appearance: fixed id {fixed_id} is not a training appearance id")
        return tuple(AppearanceSpec.single(fixed_id) for _ in range(count))
    if ids.size == 1:
        return tuple(AppearanceSpec.single(int(ids[0])) for _ in range(count))
    first = rng.integers(0, ids.size, size=count)  # (n,)
    second = rng.integers(0, ids.size - 1, size=count)  # (n,), shifted past `first` to stay distinct
    second = second + (second >= first)
    w = rng.random(count)  # (n,) w ~ U[0, 1)
    return tuple(
        AppearanceSpec((int(ids[a]), int(ids[b])), (float(wa), 1.0 - float(wa)))
        for a, b, wa in zip(first, second, w, strict=True)
    )
