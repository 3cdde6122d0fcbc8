"""A tiny pipeline on a micro toy world: every stage hands valid data to the next."""

import json
import math

import numpy as np
import torch

from lens_core.datasets import load_scene
from lens_core.datasets.toyworld import make_scene
from lens_core.lens.pose_query import PoseQuery
from lens_core.nerf.checkpoint import load_checkpoint
from lens_core.pipeline import PipelineConfig, run_pipeline, scene_stage


def test_micro_pipeline_hands_over_valid_data(tmp_path):
    torch.set_num_threads(1)
    world = make_scene("indoor", n_train=8, n_test=4, width=32, height=24, seed=3)
    scene, scene_record = scene_stage(world, tmp_path, progress=False)
    assert scene_record.numbers == {"train_frames": 8, "test_frames": 4}
    config = PipelineConfig(
        nerf_seconds=4.0, lens_preset="indoor", lens_overrides={"resolution": 8, "views_per_image": 2.0},
        regress_epochs=1, regress_steps_per_epoch=2, render_scale=0.5, progress=False,
    )
    report = run_pipeline(scene, tmp_path, config)
    assert [s.name for s in report.stages] == ["nerf", "lens", "render", "regress"]

    # NeRF -> LENS: the checkpoint rebuilds and the pose query holds 2 views per training image = 16.
    loaded = load_checkpoint(tmp_path / "nerf")
    assert loaded.scene_name == scene.name
    query = PoseQuery.load(tmp_path / "poses" / "pose_query.json")
    assert len(query) == 16
    # LENS -> render: the synthetic dataset is a scene whose poses are exactly the query's.
    synthetic = load_scene(tmp_path / "lens_views")
    assert len(synthetic) == 16
    np.testing.assert_allclose(synthetic.poses, query.poses, atol=1e-6)
    # render_scale 0.5: the 32x24 training size renders at 16x12.
    assert synthetic.image(0).shape == (12, 16, 3) and synthetic.intrinsics[0].width == 16
    # render -> regress: both regressors were evaluated on the 4 test frames.
    numbers = report.stages[-1].numbers
    assert all(math.isfinite(numbers[k]) for k in ("real_median_m", "lens_median_m", "lens_median_deg"))
    assert (tmp_path / "error_cdf.png").stat().st_size > 0
    written = json.loads((tmp_path / "report.json").read_text())
    assert [s["name"] for s in written] == ["nerf", "lens", "render", "regress"]
