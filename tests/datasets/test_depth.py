"""Depth maps: 16-bit PNG decoding, block shrinking, the 7-Scenes reader, and distances along NeRF rays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from lens_core.cameras import Intrinsics, SceneNormalization, camera_rays
from lens_core.datasets import load_scene
from lens_core.datasets.depth import DepthFiles, DepthRegistration, register_depth, shrink_depth
from lens_core.datasets.images import ImageArray
from lens_core.datasets.scene import Scene
from lens_core.nerf.bounds import SceneBounds
from lens_core.nerf.loss import nerfw_loss
from lens_core.nerf.model import RenderOutput
from lens_core.nerf.train import ray_distances

SEVEN = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "7scenes-redkitchen-subset"


def write_depth_png(path: Path, millimetres: np.ndarray) -> None:
    Image.fromarray(millimetres.astype(np.uint16)).save(path)


def test_depth_png_in_millimetres_with_invalid_values(tmp_path):
    # 1500 mm -> 1.5 m; 0 and 65535 mean "no measurement" -> NaN.
    write_depth_png(tmp_path / "d.png", np.array([[1500, 0], [65535, 250]]))
    depth = DepthFiles([tmp_path / "d.png"], units_per_scene_unit=1000.0).load(0)
    assert depth.dtype == np.float32
    assert depth[0, 0] == pytest.approx(1.5)
    assert depth[1, 1] == pytest.approx(0.25)
    assert np.isnan(depth[0, 1]) and np.isnan(depth[1, 0])


def test_shrink_averages_the_valid_values_of_each_block():
    # 2x2 blocks of a 2x4 map: (1, NaN, 3, NaN) -> mean of 1 and 3 = 2; (NaN x 4) -> NaN.
    depth = np.array([[1.0, np.nan, np.nan, np.nan], [3.0, np.nan, np.nan, np.nan]], dtype=np.float32)
    shrunk = shrink_depth(depth, 2)
    assert shrunk.shape == (1, 2)
    assert shrunk[0, 0] == pytest.approx(2.0)
    assert np.isnan(shrunk[0, 1])

def test_depth_files_downscale_as_they_load(tmp_path):
    # A 4x4 map of 1000 mm with a 3000 mm corner pixel: 2x2 block means (3 * 1000 + 3000) / 4 = 1500 mm -> 1.5 m in
    # the corner block, 1.0 m in the others.
    millimetres = np.full((4, 4), 1000)
    millimetres[0, 0] = 3000
    write_depth_png(tmp_path / "d.png", millimetres)
    files = DepthFiles([tmp_path / "d.png"], 1000.0).downscaled(2)
    np.testing.assert_allclose(files.load(0), [[1.5, 1.0], [1.0, 1.0]])
    assert files.select([0]).downscale == 2


@pytest.mark.skipif(not SEVEN.is_dir(), reason="needs ../shared/data")
def test_seven_scenes_reader_gives_the_registered_kinect_depth_of_each_frame():
    scene = load_scene(SEVEN)
    assert scene.depths is not None and len(scene.depths) == len(scene)
    raw = np.asarray(Image.open(SEVEN / scene.image_names[0].replace(".color.png", ".depth.png"))).astype(float)
    depth = scene.depth(0)
    assert depth.shape == (480, 640)
    # Registration (585 px depth camera -> 525 px colour camera, 2.6 cm apart) moves pixels but keeps the depths
    # within the transform's 2 mm z offset and its 0.5 degree tilt: the medians of the valid values agree to 2 cm.
    valid = (raw > 0) & (raw < 65535)
    assert np.nanmedian(depth) == pytest.approx(np.median(raw[valid]) / 1000.0, abs=0.02)
    # The colour camera sees a wider field (525 < 585 px), so its border has no depth: the depth camera's left
    # edge lands at column 320 - 320 * 525 / 585 = 32.8, give or take 7 px for the 2.6 cm baseline at 2 m
    # (0.0256 / 2 * 525), so the first 10 columns stay NaN.
    assert np.isnan(depth[:, :10]).all() and np.isfinite(depth[200:280, 300:340]).mean() > 0.9
    # Selecting and downscaling carry the depth maps with the frames.
    small = scene.select([3, 0]).downscaled(4)
    assert small.depth(1).shape == (120, 160)
    np.testing.assert_allclose(small.depth(1), shrink_depth(depth, 4), rtol=1e-6)


def test_registration_by_hand():
    # A 4x4 depth camera (f = 4, c = 2) sees a wall at z = 2 m. The colour camera is 2x2 (f = 2, c = 1), half the
    # focal over half the size, so the same field of view: each colour pixel receives four depth pixels, all 2 m.
    # Moving the colour camera 0.5 m back along z (depth_to_colour translation +0.5 in z) makes every z 2.5 m.
    depth_camera = Intrinsics(4, 4, fx=4.0, fy=4.0, cx=2.0, cy=2.0)
    colour_camera = Intrinsics(2, 2, fx=2.0, fy=2.0, cx=1.0, cy=1.0)
    wall = np.full((4, 4), 2.0, np.float32)
    same = register_depth(wall, DepthRegistration(depth_camera, colour_camera, np.eye(4)))
    np.testing.assert_allclose(same, np.full((2, 2), 2.0))
    back = np.eye(4)
    back[2, 3] = 0.5
    # 0.5 m further away, the wall's 4x4 footprint shrinks by 2 / 2.5 = 0.8 in the image: pixel centres at
    # x = 0.5 .. 3.5 in the depth camera land at 1 + (x - 2) / 4 * 2 * 0.8, from 0.4 to 1.6, still both columns.
    np.testing.assert_allclose(register_depth(wall, DepthRegistration(depth_camera, colour_camera, back)),
                               np.full((2, 2), 2.5))
    # A pixel with no depth gives no point: the rest still fill the grid. Two surfaces on one pixel: nearest wins.
    holes = wall.copy()
    holes[0, 0] = np.nan
    holes[3, 3] = 1.0
    out = register_depth(holes, DepthRegistration(depth_camera, colour_camera, np.eye(4)))
    assert out[1, 1] == pytest.approx(1.0) and out[0, 0] == pytest.approx(2.0)


def test_ray_distance_is_depth_over_the_rays_z_component(tmp_path):
    # A 2x2 camera with fx = fy = 1, c = (1, 1): pixel centres at (0.5, 0.5) ... give camera directions
    # (+-0.5, +-0.5, 1), norm sqrt(1.5), so the unit ray's z is 1 / sqrt(1.5) = 0.8165. A wall at z = 2 m is
    # 2 / 0.8165 = 2.4495 m along every ray; with a NeRF scale of 0.5 that is 1.2247 NeRF units.
    write_depth_png(tmp_path / "d.png", np.full((2, 2), 2000))
    camera = Intrinsics(2, 2, fx=1.0, fy=1.0, cx=1.0, cy=1.0)
    scene = _one_frame_scene(camera, DepthFiles([tmp_path / "d.png"], 1000.0))
    bounds = SceneBounds(SceneNormalization(centre=np.zeros(3), scale=0.5), 0.1, 5.0, (-1, -1, -1, 1, 1, 1))
    rays = camera_rays(np.eye(4), camera)
    np.testing.assert_allclose(ray_distances(scene, 0, 1, rays.depth_scale, bounds), [1.224745] * 4, rtol=1e-5)


def test_depth_term_of_the_loss_by_hand():
    # Rendered depths (1.0, 1.0), measured (1.5, NaN), far 2: only ray 1 counts, |1.0 - 1.5| / 2 = 0.25, times
    # lambda 0.1 = 0.025; the plain MSE term is 0 (rgb equals target), so the total is 0.025.
    out = RenderOutput(rgb=torch.zeros(2, 3), depth=torch.ones(2), accumulation=torch.ones(2))
    loss = nerfw_loss(out, torch.zeros(2, 3), 0.01, far=2.0, lambda_depth=0.1,
                      target_depth=torch.tensor([1.5, float("nan")]))
    assert float(loss.depth) == pytest.approx(0.025)
    assert float(loss.total) == pytest.approx(0.025)


def _one_frame_scene(camera: Intrinsics, depths: DepthFiles) -> Scene:
    return Scene(name="wall", poses=np.eye(4)[None], intrinsics=(camera,), split=("train",),
                 images=ImageArray(np.zeros((1, 2, 2, 3), np.float32)), image_names=("f.png",), depths=depths)
