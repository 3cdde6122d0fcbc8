"""Inference and evaluation: `PoseRegressor.localize(images) -> PoseEstimate`, median errors, CDF plots.

A `PoseRegressor` is a CoordiNet plus the normalisation of its pose targets, so estimates
come back in the scene's own units; `evaluate` reports errors in metres through the scene's
metric_scale (DESIGN.md: translation error = distance between camera centres, rotation
error = 2 acos(|<q_est, q_gt>|) in degrees; medians per scene).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from tqdm import tqdm

from lens_core.cameras import SceneNormalization, make_pose, quaternion_to_matrix
from lens_core.datasets import Scene
from lens_core.metrics import PoseErrors, pose_errors
from lens_core.regress.data import image_to_tensor
from lens_core.regress.errors import RegressError
from lens_core.regress.model import CoordiNet, PosePrediction
from lens_pictures.png import figure_png


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """Estimated camera-to-world poses with their uncertainty, in scene units."""

    translation: np.ndarray
    """(N, 3) camera centres, scene units."""
    quaternion: np.ndarray
    """(N, 4) camera-to-world rotations, unit, w first, w >= 0."""
    covariance: np.ndarray
    """(N, 6, 6) positive-definite covariance of (centre in scene units, axis-angle rotation
    error in radians); block-diagonal (PosePrediction.covariance)."""

    def __len__(self) -> int:
        return self.translation.shape[0]

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world, OpenCV axes."""
        return make_pose(quaternion_to_matrix(self.quaternion), self.translation)

    @property
    def translation_std(self) -> np.ndarray:
        """(N, 3) standard deviation of each centre coordinate, scene units."""
        return np.sqrt(np.diagonal(self.covariance, axis1=-2, axis2=-1)[:, :3])


def estimate_from_prediction(prediction: PosePrediction, normalization: SceneNormalization) -> PoseEstimate:
    """Map a prediction in the normalised frame back to scene units: x = x_n / scale + centre, so the
    translation block of the covariance is divided by scale^2 (the rotation block is unchanged)."""
    translation = normalization.points_from_nerf(prediction.translation.detach().cpu().double().numpy())
    covariance = prediction.covariance().detach().cpu().double().numpy()  # (N, 6, 6)
    jacobian = np.diag([1 / normalization.scale] * 3 + [1.0] * 3)  # d(scene pose) / d(normalised pose)
    return PoseEstimate(
        translation=translation,
        quaternion=prediction.quaternion.detach().cpu().double().numpy(),
        covariance=jacobian @ covariance @ jacobian,
    )


@dataclass
class PoseRegressor:
    """A trained CoordiNet and the normalisation of its targets: images in, poses in scene units out."""

    model: CoordiNet
    """The network (any device)."""
    normalization: SceneNormalization
    """Scene units <-> the normalised frame of the targets (fitted to the real training cameras)."""

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def predict(self, images: torch.Tensor) -> PosePrediction:
        """(B, 3, H, W) in [0, 1] at the input size -> PosePrediction, in eval mode, without gradients."""
        was_training = self.model.training
        self.model.eval()
        try:
            with torch.inference_mode():
                return self.model(images.to(self.device))
        finally:
            self.model.train(was_training)

    def localize(self, images: np.ndarray | Sequence[np.ndarray], batch_size: int = 32) -> PoseEstimate:
        """Poses of RGB images: an (N, H, W, 3) array or a sequence of (H, W, 3) arrays of any size,
        float in [0, 1] or uint8; each is resized to the network's input size."""
        if isinstance(images, np.ndarray) and images.ndim == 3:
            raise RegressError("images", "expected (N, H, W, 3) or a sequence of images; wrap one image in a list")
        if len(images) == 0:
            raise RegressError("images", "no images given")
        size = self.model.config.image_size
        parts = []
        for start in range(0, len(images), batch_size):
            chunk = [image_to_tensor(images[i], size, f"images[{i}]")
                     for i in range(start, min(start + batch_size, len(images)))]
            parts.append(self.predict(torch.stack(chunk)))
        prediction = PosePrediction(*(torch.cat([getattr(p, name) for p in parts]) for name in (
            "translation", "quaternion", "translation_log_variance", "rotation_log_variance")))
        return estimate_from_prediction(prediction, self.normalization)


def localize_scene(regressor: PoseRegressor, scene: Scene, batch_size: int = 32,
                   progress: bool | None = None) -> PoseEstimate:
    """Estimates for every frame of `scene`, loading its images batch by batch."""
    disable = not sys.stderr.isatty() if progress is None else not progress
    parts = []
    for start in tqdm(range(0, len(scene), batch_size), desc=f"localize {scene.name}", unit="batch", disable=disable):
        stop = min(start + batch_size, len(scene))
        parts.append(regressor.localize([scene.image(i) for i in range(start, stop)], batch_size))
    return PoseEstimate(*(np.concatenate([getattr(p, name) for p in parts])
                          for name in ("translation", "quaternion", "covariance")))


def evaluate(regressor: PoseRegressor, scene: Scene, split: str | None = "test", batch_size: int = 32,
             progress: bool | None = None) -> PoseErrors:
    """Errors on one split of `scene` (None: every frame), in metres via scene.metric_scale (scene
    units when it is None); see PoseErrors.median_translation_m / median_rotation_deg."""
    if split is not None and len(scene.indices(split)) == 0:
        raise RegressError(f"scene {scene.name!r}", f"split {split!r} has no frames")
    frames = scene if split is None else scene.split_scene(split)
    estimate = localize_scene(regressor, frames, batch_size, progress)
    metric_scale = 1.0 if scene.metric_scale is None else scene.metric_scale
    return pose_errors(estimate.poses, frames.poses, metric_scale=metric_scale)


ACCURACY_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0))
"""(metres, degrees) pairs whose share of frames the CDF plot reports: the fine and medium bands of the
relocalization benchmarks (Sattler et al., CVPR 2018); a frame counts when both errors are within."""


def threshold_summary(errors: PoseErrors) -> str:
    """"12% within 0.25 m / 2 deg, 40% within 0.5 m / 5 deg": the share of frames inside each threshold pair."""
    return ", ".join(f"{errors.fraction_within(t, r):.0%} within {t:g} m / {r:g} deg" for t, r in ACCURACY_THRESHOLDS)


def plot_error_cdf(errors: PoseErrors | Mapping[str, PoseErrors], path: str | Path | None = None,
                   title: str = "", translation_unit: str = "m") -> bytes:
    """PNG of the cumulative distribution of translation and rotation errors (one curve per
    entry of a mapping, e.g. {"real": ..., "real + synthetic": ...}); written to `path` if given. In metres,
    the legend gives each curve's share of frames within ACCURACY_THRESHOLDS, dotted on both axes."""
    curves = {"": errors} if isinstance(errors, PoseErrors) else dict(errors)
    if not curves:
        raise ValueError("errors: nothing to plot")
    figure = Figure(figsize=(10, 4.2), dpi=110)
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, 2)
    metric = translation_unit == "m"
    for name, err in curves.items():
        for ax, values, unit in ((axes[0], err.translation_m, translation_unit), (axes[1], err.rotation_deg, "deg")):
            ordered = np.sort(np.asarray(values, dtype=np.float64))
            share = np.arange(1, ordered.size + 1) / ordered.size
            label = f"{name + ': ' if name else ''}median {np.median(ordered):.3g} {unit}"
            if metric and ax is axes[0]:
                label += "; " + threshold_summary(err)
            ax.step(ordered, share, where="post", label=label)
    if metric:
        for t, r in ACCURACY_THRESHOLDS:
            axes[0].axvline(t, color="grey", linestyle=":", linewidth=0.8)
            axes[1].axvline(r, color="grey", linestyle=":", linewidth=0.8)
    for ax, what, unit in ((axes[0], "translation error", translation_unit), (axes[1], "rotation error", "deg")):
        ax.set_xlabel(f"{what} ({unit})")
        ax.set_ylabel("fraction of frames")
        ax.set_ylim(0, 1.02)
        ax.set_xlim(left=0)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    return figure_png(figure, path)
