"""Why NeRF-W struggles on the 7-Scenes subset: the scene's measurable facts, no training.

Measured on ../shared/data/7scenes-redkitchen-subset (train = seq-01, test = seq-02):
- bounds: the camera box, the default near/far and the occupancy grid's box against the Kinect depth
  (percentiles of the registered depth over the training frames);
- coverage: the fraction of each test frame's pixels with a depth whose 3D point lies inside at least
  one training camera's frustum (occlusion ignored), so what a perfect model could know;
- image statistics: exposure (mean intensity per training frame) and sharpness (variance of the
  Laplacian per frame, low = motion blur);
- reference PSNRs of trivial predictions on the test frames at quarter size: the test image blurred by a
  Gaussian of 1, 2 and 4 px (a model that has the geometry and colours right but is blurry), the nearest
  training image unchanged (no geometry at all), and a flat image of the test frame's mean colour.
    .venv/bin/python bench/seven_scenes_diagnosis.py
Writes bench/results/seven_scenes_diagnosis.json.
"""

from __future__ import annotations

import numpy as np
from nerf_common import REPO, command_line, machine, write_result
from scipy import ndimage

from lens_core.datasets import load_scene
from lens_core.datasets.depth import shrink_depth
from lens_core.nerf.bounds import fit_scene_bounds, scene_size

SEVEN = REPO.parent / "shared" / "data" / "7scenes-redkitchen-subset"
COVERAGE_SUBSAMPLE = 8
"""Test-frame pixels are checked on an 80 x 60 grid (every 8th pixel of 640 x 480)."""


def psnr_of(predictions: list[np.ndarray], targets: list[np.ndarray]) -> float:
    mse = float(np.mean([np.mean((p - t) ** 2) for p, t in zip(predictions, targets, strict=True)]))
    return round(float(-10.0 * np.log10(mse)), 2)


def coverage(scene, test: np.ndarray, train: np.ndarray) -> list[float]:
    """Per test frame: fraction of its depth pixels (80 x 60) that some training frustum contains."""
    fractions = []
    camera = scene.intrinsics[0]
    world_to_train = np.linalg.inv(scene.poses[train])  # (T, 4, 4)
    for i in test:
        depth = shrink_depth(scene.depth(int(i)), COVERAGE_SUBSAMPLE)  # (60, 80)
        small = camera.resized(depth.shape[1], depth.shape[0])
        rays = small.unproject(small.pixel_centres()) * depth.reshape(-1, 1)  # (P, 3) camera frame
        rays = rays[np.isfinite(rays[:, 2])]
        world = rays @ scene.poses[i][:3, :3].T + scene.poses[i][:3, 3]  # (P, 3)
        seen = np.zeros(world.shape[0], dtype=bool)
        for w2c in world_to_train:
            local = world @ w2c[:3, :3].T + w2c[:3, 3]
            z = local[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                u = camera.fx * local[:, 0] / z + camera.cx
                v = camera.fy * local[:, 1] / z + camera.cy
            seen |= (z > 0.1) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        fractions.append(float(seen.mean()))
    return fractions


def main() -> None:
    scene = load_scene(SEVEN)
    train, test = scene.indices("train"), scene.indices("test")
    bounds = fit_scene_bounds(scene)
    scale = bounds.normalization.scale
    box = np.array(bounds.aabb)
    depth_percentiles = np.nanmedian([np.nanpercentile(scene.depth(int(i)), [1, 5, 50, 95, 99])
                                      for i in train[::4]], axis=0)
    cover = coverage(scene, test, train)
    means = [float(scene.image(int(i)).mean()) for i in train]
    sharpness = [float(ndimage.laplace(scene.image(int(i)).mean(axis=-1)).var()) for i in train]
    small = scene.downscaled(4)
    targets = [small.image(int(i)) for i in test]
    centres = small.camera_centres
    nearest = [small.image(int(train[np.argmin(np.linalg.norm(centres[train] - centres[i], axis=1))])) for i in test]
    payload = {
        "machine": machine(1, None),
        "command": command_line(),
        "scene": "7scenes-redkitchen-subset (144 train, 40 test frames, 640 x 480; colour camera 525 px)",
        "bounds": {
            "camera_box_largest_edge_m": round(scene_size(scene.select(train)), 3),
            "near_m": round(bounds.near / scale, 3),
            "far_m": round(bounds.far / scale, 3),
            "grid_box_edges_m": [round(float(e), 2) for e in (box[3:] - box[:3]) / scale],
            "depth_percentiles_m": {f"p{p}": round(float(v), 2) for p, v in zip((1, 5, 50, 95, 99),
                                                                               depth_percentiles, strict=True)},
        },
        "test_pixels_inside_a_training_frustum": {"mean": round(float(np.mean(cover)), 3),
                                                   "min": round(float(np.min(cover)), 3),
                                                   "p10": round(float(np.percentile(cover, 10)), 3)},
        "exposure_mean_intensity": {"min": round(min(means), 3), "max": round(max(means), 3),
                                    "std": round(float(np.std(means)), 3)},
        "sharpness_laplacian_variance": {f"p{p}": round(float(np.percentile(sharpness, p)), 5) for p in (10, 50, 90)},
        "reference_psnr_db_quarter_size": {
            **{f"test_image_blurred_{s}px": psnr_of([ndimage.gaussian_filter(t, (s, s, 0)) for t in targets],
                                                    targets) for s in (1, 2, 4)},
            "nearest_training_image": psnr_of(nearest, targets),
            "flat_mean_colour": psnr_of([np.broadcast_to(t.mean(axis=(0, 1)), t.shape) for t in targets], targets),
        },
    }
    path = write_result("seven_scenes_diagnosis", payload)
    for key, value in payload.items():
        if key not in ("machine", "command"):
            print(f"{key}: {value}")
    print(f"-> {path}")


if __name__ == "__main__":
    main()
