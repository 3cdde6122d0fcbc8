"""From a scene and its density field to the views to render (LENS sec. 3.2-3.4), in one call.

`plan_virtual_views` builds the density volume, places and orients the virtual cameras
and draws their appearances; `save_plan` writes what the render jobs and the reports use:
the pose query (JSON and a Cambridge-format txt), the volume `.npz`, the two PNGs and a
summary. The CLI (`lens poses`), the workers and the benchmarks call these.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lens_core.cameras import SceneNormalization
from lens_core.datasets import Scene
from lens_core.datasets.cambridge import write_cambridge_txt
from lens_core.lens.plots import plot_density_slice, plot_top_down
from lens_core.lens.pose_query import PoseQuery, appearance_plan
from lens_core.lens.presets import LensConfig
from lens_core.lens.virtual_cameras import (
    VirtualCameraError,
    VirtualCameras,
    generate_virtual_cameras,
    virtual_camera_count,
)
from lens_core.lens.volume import DensityVolume, SigmaFn, build_density_volume
from lens_core.stopping import StopFn

POSE_QUERY_FILE = "pose_query.json"
CAMBRIDGE_FILE = "virtual_poses.txt"
VOLUME_FILE = "density_volume.npz"
TOP_DOWN_FILE = "top_down.png"
SLICE_FILE = "density_slice.png"
SUMMARY_FILE = "summary.json"
VIRTUAL_NAME = "virtual/{index:06d}.png"


@dataclass(frozen=True, eq=False)
class LensPlan:
    """The virtual views of one scene, and what they were made from."""

    scene_name: str
    """Scene the views belong to."""
    config: LensConfig
    """Parameters used (metric units as given)."""
    volume: DensityVolume | None
    """The density volume, or None when density pruning was off."""
    cameras: VirtualCameras
    """Placed and oriented virtual cameras."""
    query: PoseQuery
    """The views to render."""
    train_poses: np.ndarray
    """(N, 4, 4) training poses used."""
    test_centres: np.ndarray
    """(T, 3) test camera centres (for the plots)."""
    metric_scale: float | None
    """Metres per scene unit, or None."""
    volume_seconds: float
    """Time spent building the volume."""
    camera_seconds: float
    """Time spent placing and orienting the cameras."""

    def summary(self) -> dict:
        """Counts, final grid ratio, timings and parameters, for the CLI, the API and reports."""
        return {
            "scene": self.scene_name,
            "preset": self.config.preset,
            "metric_scale": self.metric_scale,
            "train_images": int(len(self.train_poses)),
            "virtual_cameras": len(self.cameras),
            "grid_ratio": self.cameras.grid_ratio,
            "grid_spacing": self.cameras.spacing,
            "grid_iterations": self.cameras.iterations,
            "surviving_candidates": self.cameras.candidate_count,
            "density_pruning": self.cameras.density_pruned,
            "dense_points": None if self.volume is None else len(self.volume),
            "density_threshold_scene": None if self.volume is None else self.volume.threshold,
            "opacity_threshold": None if self.volume is None else self.volume.opacity_threshold,
            "volume_grid_shape": None if self.volume is None else list(self.volume.grid.shape),
            "volume_seconds": round(self.volume_seconds, 4),
            "camera_seconds": round(self.camera_seconds, 4),
            "seed": self.query.seed,
            "volume_config": asdict(self.config.volume),
            "camera_config": asdict(self.config.cameras),
        }


@dataclass(frozen=True)
class PlanFiles:
    """Paths written by `save_plan`."""

    pose_query: Path
    """The pose-query JSON the render jobs consume."""
    cambridge_txt: Path
    """The same poses as a Cambridge Landmarks pose file."""
    volume: Path | None
    """The density volume `.npz` (None without a volume)."""
    top_down_png: Path
    """Figure-4-style top-down plot."""
    density_slice_png: Path | None
    """Slice of the density volume (None without a volume)."""
    summary: Path
    """`LensPlan.summary()` as JSON."""


def unit_label(metric_scale: float | None) -> str:
    """Axis unit for plots of scene coordinates."""
    if metric_scale is None:
        return "scene units"
    return "m" if metric_scale == 1.0 else f"scene units of {metric_scale:g} m"


def virtual_query(scene: Scene, poses: np.ndarray, nearest_train: np.ndarray, seed: int,
                  appearance_id: int | None = None) -> PoseQuery:
    """The pose query of virtual cameras: each view named virtual/NNNNNN.png, with the intrinsics of the training
    camera whose rotation it copied (`nearest_train` indexes the training frames) and an appearance interpolated
    between two training ones (LENS sec. 3.4; its own stream spawned from `seed`), or `appearance_id` for all."""
    train = scene.indices("train")
    appearance_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(3)[2])
    return PoseQuery(
        scene_name=scene.name,
        names=tuple(VIRTUAL_NAME.format(index=i) for i in range(len(poses))),
        poses=poses,
        intrinsics=tuple(scene.intrinsics[train[k]] for k in nearest_train),
        appearance=appearance_plan(scene.appearance_ids[train], len(poses), appearance_rng, appearance_id),
        metric_scale=scene.metric_scale,
        seed=seed,
    )


def plan_virtual_views(
    scene: Scene,
    sigma_fn: SigmaFn | None,
    config: LensConfig,
    seed: int = 0,
    appearance_id: int | None = None,
    progress: bool | None = None,
    volume: DensityVolume | None = None,
    nerf_normalization: SceneNormalization | None = None,
    should_stop: StopFn | None = None,
) -> LensPlan:
    """Density volume, virtual cameras and appearances for the training frames of `scene`.

    `sigma_fn` maps (N, 3) scene points to (N,) density per scene unit; None, or
    `config.cameras.density_pruning` False, skips the volume (the paper's ablation). A
    `volume` built earlier (for example on a GPU worker) is used instead of `sigma_fn`. Each
    view takes the intrinsics of the training camera whose rotation it copied, and a random
    interpolation of two training appearances (or `appearance_id` for all).
    `nerf_normalization` (the NeRF's) makes a density-form threshold per NeRF unit
    (`build_density_volume`). `should_stop()` is asked between density chunks and candidate grids: True ends
    the plan with lens_core.stopping.Stopped.
    """
    train = scene.indices("train")
    if len(train) == 0:
        raise VirtualCameraError(f"scene {scene.name!r}: has no training frames")
    train_poses = scene.poses[train]
    started = time.perf_counter()
    if not config.cameras.density_pruning:
        volume = None
    elif volume is None and sigma_fn is not None:
        volume = build_density_volume(sigma_fn, scene.camera_centres[train], config.volume, scene.metric_scale,
                                      progress, nerf_normalization, should_stop)
    volume_seconds = time.perf_counter() - started
    started = time.perf_counter()
    count = virtual_camera_count(len(train), config.cameras.views_per_image)
    cameras = generate_virtual_cameras(train_poses, volume, config.cameras, count, seed, scene.metric_scale,
                                       should_stop)
    camera_seconds = time.perf_counter() - started
    query = virtual_query(scene, cameras.poses, cameras.nearest_train, seed, appearance_id)
    return LensPlan(
        scene_name=scene.name,
        config=config,
        volume=volume,
        cameras=cameras,
        query=query,
        train_poses=train_poses,
        test_centres=scene.camera_centres[scene.indices("test")],
        metric_scale=scene.metric_scale,
        volume_seconds=volume_seconds,
        camera_seconds=camera_seconds,
    )


def save_plan(plan: LensPlan, folder: str | Path, extra_summary: dict | None = None) -> PlanFiles:
    """Write the pose query (JSON + Cambridge txt), volume, PNGs and summary (plus `extra_summary`) into `folder`."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    plan.query.save(folder / POSE_QUERY_FILE)
    cambridge = write_cambridge_txt(folder / CAMBRIDGE_FILE, plan.query.names, plan.query.poses)
    unit = unit_label(plan.metric_scale)
    title = f"LENS virtual cameras: {plan.scene_name} ({plan.config.preset})"
    if not plan.cameras.density_pruned:
        title += ", no density pruning"
    d_sigma = plan.config.cameras.scene_distances(plan.metric_scale).min_density_distance
    plot_top_down(plan.train_poses, plan.cameras.positions, None if plan.volume is None else plan.volume.points,
                  plan.test_centres, height_margin=d_sigma or None, title=title, unit=unit, path=folder / TOP_DOWN_FILE,
                  virtual_poses=plan.cameras.poses)
    volume_path = slice_path = None
    if plan.volume is not None:
        volume_path = plan.volume.save(folder / VOLUME_FILE)
        slice_path = folder / SLICE_FILE
        plot_density_slice(plan.volume, plan.train_poses, plan.cameras.positions,
                           title=f"{plan.scene_name} density", unit=unit, path=slice_path)
    summary_path = folder / SUMMARY_FILE
    summary_path.write_text(json.dumps({**plan.summary(), **(extra_summary or {})}, indent=2) + "\n",
                            encoding="utf-8")
    return PlanFiles(
        pose_query=folder / POSE_QUERY_FILE,
        cambridge_txt=cambridge,
        volume=volume_path,
        top_down_png=folder / TOP_DOWN_FILE,
        density_slice_png=slice_path,
        summary=summary_path,
    )
