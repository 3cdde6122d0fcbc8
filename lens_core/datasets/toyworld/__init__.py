"""Toy world: a procedural scene with exact ground truth for CPU-sized end-to-end LENS experiments.

Two presets built from a seed: `outdoor` (a paved square ringed by textured buildings, a
sky, cameras walking at 1.6 m on the ground plane, tens of metres) and `indoor` (a
furnished room, hand-held cameras at 0.9-1.7 m moving in 3D, a few metres). Units are
metres (metric_scale 1.0); the world frame has z up with the ground / floor at z = 0;
poses are OpenCV camera-to-world.

Ground truth: an exact ray-cast renderer (analytic ray-box and ray-plane hits) that draws
any pose with any Intrinsics and returns colour, z-depth and ray distance (inf for the
sky); the exact density `sigma_fn` (ToyWorldConfig.density, 1e3 per metre by default,
in matter and 0 in free space); and `render_images` for true images at any poses (the
oracle experiment: LENS's virtual cameras rendered by the world instead of a NeRF).

    world = make_world("indoor", seed=0)
    view = world.render(world.test_poses[0])            # Render(rgb, depth, distance, surface)
    scene = make_scene("outdoor", n_train=100, n_test=30)  # a lazily rendered Scene
    write_scene(scene, "out/toy")                       # PNGs + transforms.json for load_scene
"""

from lens_core.datasets.toyworld.config import PRESETS, ToyWorldConfig, toy_world_config
from lens_core.datasets.toyworld.export import write_scene
from lens_core.datasets.toyworld.geometry import Boxes, Geometry, RayHits
from lens_core.datasets.toyworld.trajectories import CameraPaths, LoopPath, poses_from_angles
from lens_core.datasets.toyworld.world import Render, ToyWorld, make_scene, make_world

__all__ = [
    "PRESETS",
    "Boxes",
    "CameraPaths",
    "Geometry",
    "LoopPath",
    "RayHits",
    "Render",
    "ToyWorld",
    "ToyWorldConfig",
    "make_scene",
    "make_world",
    "poses_from_angles",
    "toy_world_config",
    "write_scene",
]
