"""Localization metrics (DESIGN.md): translation error = distance between camera centres,
rotation error = 2 * acos(|<q_est, q_gt>|) in degrees; medians per scene, and the mean of
per-scene medians across scenes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from lens_core.cameras import matrix_to_quaternion, quaternion_angle_deg


@dataclass(frozen=True)
class PoseErrors:
    """Per-frame errors of estimated poses against ground truth."""

    translation_m: np.ndarray
    """(N,) distance between estimated and true camera centres, in metres."""
    rotation_deg: np.ndarray
    """(N,) angle of the relative rotation, in degrees."""

    @property
    def median_translation_m(self) -> float:
        return float(np.median(self.translation_m))

    @property
    def median_rotation_deg(self) -> float:
        return float(np.median(self.rotation_deg))

    def fraction_within(self, translation_m: float, rotation_deg: float) -> float:
        """Share of frames with both errors under the thresholds (e.g. 5 cm, 5 deg)."""
        ok = (self.translation_m <= translation_m) & (self.rotation_deg <= rotation_deg)
        return float(np.mean(ok))


def pose_errors(estimated: np.ndarray, ground_truth: np.ndarray, metric_scale: float = 1.0) -> PoseErrors:
    """Errors of (N, 4, 4) estimated camera-to-world poses; `metric_scale` = metres per unit."""
    est = np.asarray(estimated, dtype=np.float64)
    gt = np.asarray(ground_truth, dtype=np.float64)
    if est.shape != gt.shape or est.ndim != 3 or est.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected two (N, 4, 4) arrays of equal shape, got {est.shape} and {gt.shape}")
    translation = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=-1) * metric_scale
    rotation = quaternion_angle_deg(matrix_to_quaternion(est[:, :3, :3]), matrix_to_quaternion(gt[:, :3, :3]))
    return PoseErrors(translation_m=translation, rotation_deg=rotation)


@dataclass(frozen=True)
class SceneMedians:
    """Median errors of one scene."""

    translation_m: float
    rotation_deg: float


def mean_of_medians(per_scene: Mapping[str, PoseErrors]) -> SceneMedians:
    """The mean over scenes of each scene's median errors (how the paper's tables average)."""
    if not per_scene:
        raise ValueError("per_scene: at least one scene is needed")
    return SceneMedians(
        translation_m=float(np.mean([e.median_translation_m for e in per_scene.values()])),
        rotation_deg=float(np.mean([e.median_rotation_deg for e in per_scene.values()])),
    )
