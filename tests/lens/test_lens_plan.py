"""plan_virtual_views / save_plan: a scene plus a density field to the files the render jobs read."""

import json

import numpy as np
from lens_analytic import AnalyticField

from lens_core.cameras import Intrinsics, look_at
from lens_core.datasets import Scene
from lens_core.datasets.images import ImageArray
from lens_core.lens import PoseQuery, build_density_volume, lens_preset, plan_virtual_views, save_plan


def ring_scene() -> Scene:
    """16 training cameras on a circle of radius 3 m at 1.5 m, then 4 test cameras; widths differ per frame."""
    angles = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    centres = np.column_stack([3 * np.cos(angles), 3 * np.sin(angles), np.full(20, 1.5)])
    poses = np.stack([look_at(c, [0, 0, 1.5], up=[0, 0, 1]) for c in centres])
    intrinsics = tuple(Intrinsics(100 + i, 80, 90.0, 90.0, 50.0, 40.0) for i in range(20))
    return Scene(name="ring", poses=poses, intrinsics=intrinsics, split=("train",) * 16 + ("test",) * 4,
                 images=ImageArray(np.zeros((20, 2, 2, 3), dtype=np.float32)),
                 image_names=tuple(f"f{i}.png" for i in range(20)), appearance_ids=np.arange(100, 120),
                 metric_scale=1.0)


FIELD = AnalyticField(np.array([[0.0, 0.0, 1.5]]), np.array([1.5]), np.zeros((0, 3)), np.zeros((0, 3)))


def test_plan_uses_nearest_camera_intrinsics_and_training_appearances(tmp_path):
    scene = ring_scene()
    config = lens_preset("outdoor", resolution=16, max_train_distance=2.0, views_per_image=3.0)
    plan = plan_virtual_views(scene, FIELD.sigma_fn, config, seed=4, progress=False)
    # 3 views per real image x 16 training frames.
    assert len(plan.query) == 48 and len(plan.cameras) == 48
    train = scene.indices("train")
    for k, intrinsics in zip(plan.cameras.nearest_train, plan.query.intrinsics, strict=True):
        assert intrinsics == scene.intrinsics[train[k]]
    # Appearances mix the training ids 100..115, never the test ids 116..119.
    assert {i for spec in plan.query.appearance for i in spec.ids} <= set(range(100, 116))
    # A volume built earlier gives the same plan.
    volume = build_density_volume(FIELD.sigma_fn, scene.camera_centres[train], config.volume, 1.0, False)
    again = plan_virtual_views(scene, None, config, seed=4, volume=volume)
    np.testing.assert_array_equal(again.query.poses, plan.query.poses)
    assert again.query.appearance == plan.query.appearance

    files = save_plan(plan, tmp_path / "out")
    loaded = PoseQuery.load(files.pose_query)
    np.testing.assert_allclose(loaded.poses, plan.query.poses)
    summary = json.loads(files.summary.read_text())
    assert summary["virtual_cameras"] == 48 and summary["train_images"] == 16 and summary["seed"] == 4
    assert summary["dense_points"] == len(plan.volume) and summary["camera_config"]["max_train_distance"] == 2.0
    for path in (files.cambridge_txt, files.volume, files.top_down_png, files.density_slice_png):
        assert path.is_file() and path.stat().st_size > 0


def test_density_pruning_switch_skips_the_volume(tmp_path):
    scene = ring_scene()
    config = lens_preset("outdoor", resolution=16, max_train_distance=2.0, density_pruning=False)
    calls = []
    plan = plan_virtual_views(scene, lambda p: calls.append(len(p)) or FIELD.sigma_fn(p), config, seed=0)
    assert calls == [] and plan.volume is None and not plan.cameras.density_pruned
    files = save_plan(plan, tmp_path)
    assert files.volume is None and files.density_slice_png is None and files.top_down_png.is_file()
