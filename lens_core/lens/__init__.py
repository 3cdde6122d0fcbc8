"""LENS (Moreau et al., CoRL 2021) sec. 3.2-3.4: density volume, virtual cameras, pose queries, plots.

Everything works in scene coordinates through a density callback
`sigma_fn(points (N, 3)) -> (N,) density per scene unit`; config distances are metres.
"""

from lens_core.lens.plan import LensPlan, PlanFiles, plan_virtual_views, save_plan
from lens_core.lens.plots import plot_density_slice, plot_top_down
from lens_core.lens.pose_query import AppearanceSpec, PoseQuery, PoseQueryError, appearance_plan
from lens_core.lens.presets import PRESET_NAMES, LensConfig, LensConfigError, lens_preset, parse_override
from lens_core.lens.virtual_cameras import (
    CameraPlane,
    CandidateGrid,
    PrunedCandidates,
    VirtualCameraConfig,
    VirtualCameraError,
    VirtualCameras,
    candidate_grid,
    estimate_up,
    fit_camera_plane,
    generate_virtual_cameras,
    orient_virtual_cameras,
    place_virtual_cameras,
    prune_candidates,
    select_uniform,
    virtual_camera_count,
)
from lens_core.lens.volume import (
    DensityVolume,
    DensityVolumeConfig,
    DensityVolumeError,
    OccupancyAgreement,
    SigmaFn,
    VolumeGrid,
    build_density_volume,
    camera_box,
    grow_box,
    occupancy_agreement,
)

__all__ = [
    "PRESET_NAMES",
    "AppearanceSpec",
    "CameraPlane",
    "CandidateGrid",
    "DensityVolume",
    "DensityVolumeConfig",
    "DensityVolumeError",
    "LensConfig",
    "LensConfigError",
    "LensPlan",
    "OccupancyAgreement",
    "PlanFiles",
    "PoseQuery",
    "PoseQueryError",
    "PrunedCandidates",
    "SigmaFn",
    "VirtualCameraConfig",
    "VirtualCameraError",
    "VirtualCameras",
    "VolumeGrid",
    "appearance_plan",
    "build_density_volume",
    "camera_box",
    "candidate_grid",
    "estimate_up",
    "fit_camera_plane",
    "generate_virtual_cameras",
    "grow_box",
    "lens_preset",
    "occupancy_agreement",
    "orient_virtual_cameras",
    "parse_override",
    "place_virtual_cameras",
    "plan_virtual_views",
    "plot_density_slice",
    "plot_top_down",
    "prune_candidates",
    "save_plan",
    "select_uniform",
    "virtual_camera_count",
]
