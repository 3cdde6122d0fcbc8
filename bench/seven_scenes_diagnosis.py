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
  training image unchanged (no geometry at all), and a flat image of the test frame's mean colour;
- photometric consistency by depth warping, at full size: every pixel of a target frame with a Kinect depth
  is lifted to 3D, moved into a source frame by the two poses and its colour compared, bilinearly sampled,
  with the source's colour there (occlusion ignored, so a wider baseline scores lower). For pairs of
  neighbouring training frames (5 source frames apart) under four calibrations: the shipped one (colour camera
  525 px, depth registered with the Kinect's depth-to-colour transform, poses taken as the colour camera's),
  the same with the poses taken as the depth camera's, and unregistered depth read as colour-camera depth at
  525 px and at 585 px; if the calibration were wrong, neighbours would disagree. Then, for every second test
  frame, the best single training frame within 0.5 m and 30 degrees, with its viewing angle: what the
  training set shows of that view;
- a nearest-ray oracle at quarter size, on the 10 test frames that nerf_quality's 7-Scenes rows score: each test
  pixel is lifted to 3D with the test frame's own Kinect depth and coloured from the training frame that sees the
  point (not occluded by its own depth map) along the ray closest in angle to the test camera's. That is a renderer
  with perfect geometry and the training images' colours, so its PSNR says how much of the gap to 20 dB is
  geometry and how much is what the training images show of the test view (exposure, blur, view-dependent light);
  and NeRF-W's own test protocol on it: a per-channel colour map fitted on the left half, scored on the right.
    .venv/bin/python bench/seven_scenes_diagnosis.py
Writes bench/results/seven_scenes_diagnosis.json.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from nerf_common import REPO, command_line, machine, write_result
from PIL import Image
from scipy import ndimage

from lens_core.cameras import Intrinsics
from lens_core.datasets import load_scene
from lens_core.datasets.depth import shrink_depth
from lens_core.datasets.seven_scenes import (
    COLOUR_INTRINSICS,
    DEPTH_INTRINSICS,
    DEPTH_INVALID,
    DEPTH_TO_COLOUR,
    DEPTH_UNITS_PER_METRE,
)
from lens_core.nerf.bounds import fit_scene_bounds, scene_size
from lens_core.nerf.loss import psnr

SEVEN = REPO.parent / "shared" / "data" / "7scenes-redkitchen-subset"
COVERAGE_SUBSAMPLE = 8
"""Test-frame pixels are checked on an 80 x 60 grid (every 8th pixel of 640 x 480)."""
ORACLE_VIEWS = 10
"""Test frames of the nearest-ray oracle: the 10 that nerf_quality's 7-Scenes rows score (--seven-eval-views 10)."""
ORACLE_BLENDS = (1, 4)
"""The oracle colours a pixel from the nearest ray alone, and from the mean of the 4 nearest (less sensor noise,
more blur where the geometry or the poses are off)."""


def psnr_of(predictions: list[np.ndarray], targets: list[np.ndarray]) -> float:
    mse = float(np.mean([np.mean((p - t) ** 2) for p, t in zip(predictions, targets, strict=True)]))
    return to_db(mse)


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


@dataclass(frozen=True)
class RawFrame:
    """One 7-Scenes frame as stored: colour, the depth camera's own depth map, the pose file."""

    colour: np.ndarray
    """(480, 640, 3) float in [0, 1]."""
    depth: np.ndarray
    """(480, 640) metres along the depth camera's axis, NaN where invalid."""
    pose: np.ndarray
    """(4, 4) camera-to-world, OpenCV axes."""


@dataclass(frozen=True)
class Calibration:
    """How depth pixels become colour-camera points, and which camera the poses belong to."""

    colour_focal: float
    depth_camera: Intrinsics
    depth_to_colour: np.ndarray
    poses_of_depth_camera: bool


CALIBRATIONS = {
    "shipped: 525 px, registered, poses of the colour camera": Calibration(525.0, DEPTH_INTRINSICS, DEPTH_TO_COLOUR,
                                                                           False),
    "525 px, registered, poses of the depth camera": Calibration(525.0, DEPTH_INTRINSICS, DEPTH_TO_COLOUR, True),
    "525 px, unregistered (depth read as colour-camera depth)": Calibration(525.0, COLOUR_INTRINSICS, np.eye(4),
                                                                            False),
    "585 px, unregistered": Calibration(585.0, DEPTH_INTRINSICS, np.eye(4), False),
}


def raw_frame(scene, index: int) -> RawFrame:
    path = SEVEN / scene.image_names[index]
    colour = np.asarray(Image.open(path), dtype=np.float32)[..., :3] / 255.0
    stored = np.asarray(Image.open(str(path).replace(".color.png", ".depth.png"))).astype(np.float64)
    depth = np.where(np.isin(stored, DEPTH_INVALID), np.nan, stored / DEPTH_UNITS_PER_METRE)
    return RawFrame(colour, depth, scene.poses[index])


def bilinear(image: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """(H, W, 3) image at (N, 2) continuous pixel coordinates (pixel centres at +0.5) -> (N, 3)."""
    x, y = xy[:, 0] - 0.5, xy[:, 1] - 0.5
    x0 = np.clip(np.floor(x).astype(int), 0, image.shape[1] - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, image.shape[0] - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx
    bottom = image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


def warp_mse(target: RawFrame, source: RawFrame, calibration: Calibration) -> float:
    """Mean squared colour difference between the target's depth pixels and where they land in the source."""
    colour_camera = dataclasses.replace(COLOUR_INTRINSICS, fx=calibration.colour_focal, fy=calibration.colour_focal)
    z = target.depth.reshape(-1)
    valid = np.isfinite(z)
    in_depth = calibration.depth_camera.unproject(calibration.depth_camera.pixel_centres()[valid]) * z[valid, None]
    transform = calibration.depth_to_colour
    in_colour = in_depth @ transform[:3, :3].T + transform[:3, 3]  # (V, 3) target colour camera
    if calibration.poses_of_depth_camera:
        world = in_depth @ target.pose[:3, :3].T + target.pose[:3, 3]
        in_source = (world - source.pose[:3, 3]) @ source.pose[:3, :3]
        in_source = in_source @ transform[:3, :3].T + transform[:3, 3]
    else:
        world = in_colour @ target.pose[:3, :3].T + target.pose[:3, 3]
        in_source = (world - source.pose[:3, 3]) @ source.pose[:3, :3]  # (V, 3) source colour camera
    ahead = in_source[:, 2] > 0.1
    at_target = colour_camera.project(in_colour[ahead])
    at_source = colour_camera.project(in_source[ahead])

    def inside(xy: np.ndarray) -> np.ndarray:
        return (xy[:, 0] >= 0.5) & (xy[:, 0] < 639.5) & (xy[:, 1] >= 0.5) & (xy[:, 1] < 479.5)

    both = inside(at_target) & inside(at_source)
    return float(np.mean((bilinear(target.colour, at_target[both]) - bilinear(source.colour, at_source[both])) ** 2))


OCCLUSION_TOLERANCE_M = 0.05
"""A source sees a target's 3D point when its own Kinect depth there is within this of the point's depth."""


def nearest_ray_image(target: RawFrame, sources: list[RawFrame], camera: Intrinsics,
                      blend: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The target's pixels coloured from the training frames, with the target's own (measured) geometry.

    Every target pixel with a depth is lifted to its 3D point; each source that sees the point (in frame, in
    front, and its own depth there within OCCLUSION_TOLERANCE_M of the point's, so not occluded) offers its
    bilinearly sampled colour, and the `blend` sources whose rays to the point are closest in angle to the
    target's ray give the mean of theirs (unstructured lumigraph's nearest rays; 1: the nearest ray alone).
    Returns the image (H, W, 3) and the mask of pixels that some source saw (H, W): a renderer with perfect
    geometry and the training images' colours.
    """
    height, width = target.depth.shape
    z = target.depth.reshape(-1)
    valid = np.isfinite(z)
    local = camera.unproject(camera.pixel_centres()[valid]) * z[valid, None]  # (V, 3) target camera
    world = local @ target.pose[:3, :3].T + target.pose[:3, 3]  # (V, 3)
    to_target = target.pose[:3, 3] - world
    to_target /= np.linalg.norm(to_target, axis=1, keepdims=True)
    cosines = np.full((len(sources), world.shape[0]), -np.inf)  # (S, V), -inf where the source does not see
    colours = np.zeros((len(sources), world.shape[0], 3))  # (S, V, 3)
    for k, source in enumerate(sources):
        in_source = (world - source.pose[:3, 3]) @ source.pose[:3, :3]  # (V, 3) source camera
        ahead = in_source[:, 2] > 0.1
        xy = np.full((world.shape[0], 2), -1.0)
        xy[ahead] = camera.project(in_source[ahead])
        inside = ahead & (xy[:, 0] >= 0.5) & (xy[:, 0] <= width - 0.5) & (xy[:, 1] >= 0.5) & (xy[:, 1] <= height - 0.5)
        measured = np.full(world.shape[0], np.nan)
        measured[inside] = source.depth[xy[inside, 1].astype(int), xy[inside, 0].astype(int)]
        with np.errstate(invalid="ignore"):
            sees = inside & (np.abs(measured - in_source[:, 2]) < OCCLUSION_TOLERANCE_M)
        to_source = source.pose[:3, 3] - world[sees]
        cosines[k, sees] = np.sum(to_target[sees] * to_source, axis=1) / np.linalg.norm(to_source, axis=1)
        colours[k, sees] = bilinear(source.colour, xy[sees])
    nearest = np.argsort(-cosines, axis=0)[:blend]  # (B, V) the closest rays first
    seen = np.isfinite(np.take_along_axis(cosines, nearest, axis=0))  # (B, V)
    picked = np.take_along_axis(colours, nearest[..., None], axis=0)  # (B, V, 3)
    count = seen.sum(axis=0)  # (V,)
    image = np.zeros((height * width, 3))
    mask = np.zeros(height * width, dtype=bool)
    image[valid] = (picked * seen[..., None]).sum(axis=0) / np.maximum(count, 1)[:, None]
    mask[valid] = count > 0
    return image.reshape(height, width, 3), mask.reshape(height, width)


def left_half_colour_correction(image: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """NeRF-W's test protocol (section 6.1: the appearance embedding is fitted on the left half of a test image and
    scored on the right), with a per-channel gain and offset standing in for the embedding: the right half's MSE as
    rendered, and after the least-squares colour map fitted on the left half's scored pixels."""
    left, right = mask.copy(), mask.copy()
    left[:, image.shape[1] // 2:] = False
    right[:, : image.shape[1] // 2] = False
    corrected = np.empty_like(image)
    for c in range(3):
        gain, offset = np.polyfit(image[left][:, c], truth[left][:, c], 1)
        corrected[..., c] = gain * image[..., c] + offset
    return (float(np.mean((image[right] - truth[right]) ** 2)),
            float(np.mean((corrected[right] - truth[right]) ** 2)))


def nearest_ray_oracle(scene, train: np.ndarray, test: np.ndarray, views: int) -> dict:
    """The nearest-ray images of each test frame that nerf_quality scores, at its quarter size, against the truth,
    for each of ORACLE_BLENDS; scored on the pixels that have a depth and that some training frame sees."""
    small = scene.downscaled(4)
    camera = small.intrinsics[0]

    def frame(i: int) -> RawFrame:
        return RawFrame(small.image(i), small.depth(i), small.poses[i])

    sources = [frame(int(j)) for j in train]
    scored = test[np.linspace(0, len(test) - 1, views).round().astype(int)]  # the frames NerfTrainer evaluates
    errors: dict[int, list[float]] = {b: [] for b in ORACLE_BLENDS}
    halves: dict[str, list[float]] = {"as_rendered": [], "colour_fitted_on_left_half": []}
    rows = []
    for t in scored:
        target = frame(int(t))
        row = {"test_frame": scene.image_names[int(t)],
               "depth_fraction": round(float(np.isfinite(target.depth).mean()), 3)}
        for blend in ORACLE_BLENDS:
            image, mask = nearest_ray_image(target, sources, camera, blend)
            errors[blend].append(float(np.mean((image[mask] - target.colour[mask]) ** 2)))
            row["scored_fraction"] = round(float(mask.mean()), 3)
            row[f"psnr_db_blend_{blend}"] = to_db(errors[blend][-1])
        right_raw, right_corrected = left_half_colour_correction(image, target.colour, mask)
        halves["as_rendered"].append(right_raw)
        halves["colour_fitted_on_left_half"].append(right_corrected)
        rows.append(row)
    return {
        "views": len(rows),
        "size": f"{camera.width} x {camera.height}",
        "occlusion_tolerance_m": OCCLUSION_TOLERANCE_M,
        **{f"psnr_db_blend_{b}": to_db(float(np.mean(e))) for b, e in errors.items()},
        "scored_fraction_mean": round(float(np.mean([r["scored_fraction"] for r in rows])), 3),
        f"right_half_psnr_db_blend_{ORACLE_BLENDS[-1]}": {k: to_db(float(np.mean(v))) for k, v in halves.items()},
        "test_frames": rows,
    }


def to_db(mse: float) -> float:
    return round(psnr(mse), 2)


def warp_consistency(scene, train: np.ndarray, test: np.ndarray) -> dict:
    """Neighbouring training frames under each calibration; the best training frame of every second test frame."""
    frames: dict[int, RawFrame] = {}

    def frame(i: int) -> RawFrame:
        if i not in frames:
            frames[i] = raw_frame(scene, i)
        return frames[i]

    pairs = [(int(train[k]), int(train[k + 1])) for k in range(0, len(train) - 1, 7)]
    neighbours = {name: to_db(float(np.mean([warp_mse(frame(b), frame(a), c) for a, b in pairs])))
                  for name, c in CALIBRATIONS.items()}
    shipped = next(iter(CALIBRATIONS.values()))
    per_test = []
    for t in test[::2]:
        target = raw_frame(scene, int(t))  # not cached: each test frame is read once
        best = None
        for j in train:
            pose = scene.poses[int(j)]
            distance = float(np.linalg.norm(pose[:3, 3] - target.pose[:3, 3]))
            angle = float(np.degrees(np.arccos(np.clip(pose[:3, 2] @ target.pose[:3, 2], -1.0, 1.0))))
            if distance < 0.5 and angle < 30.0:
                db = to_db(warp_mse(target, frame(int(j)), shipped))
                if best is None or db > best["psnr_db"]:
                    best = {"psnr_db": db, "distance_m": round(distance, 2), "angle_deg": round(angle, 1)}
        per_test.append({"test_frame": scene.image_names[int(t)], "best_training_frame": best})
    scores = [r["best_training_frame"]["psnr_db"] for r in per_test if r["best_training_frame"]]
    return {
        "neighbouring_training_frames_psnr_db": neighbours,
        "neighbouring_pairs": len(pairs),
        "test_frames_best_training_frame_psnr_db": {"mean": round(float(np.mean(scores)), 2),
                                                    "min": round(float(np.min(scores)), 2),
                                                    "max": round(float(np.max(scores)), 2)},
        "test_frames": per_test,
    }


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
        "warp_consistency_full_size": warp_consistency(scene, train, test),
        "nearest_ray_oracle_quarter_size": nearest_ray_oracle(scene, train, test, ORACLE_VIEWS),
    }
    path = write_result("seven_scenes_diagnosis", payload)
    for key, value in payload.items():
        if key not in ("machine", "command"):
            print(f"{key}: {value}")
    print(f"-> {path}")


if __name__ == "__main__":
    main()
