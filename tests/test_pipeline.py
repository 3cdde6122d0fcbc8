"""A tiny pipeline on a micro toy world: every stage hands valid data to the next."""

import json
import math

import numpy as np
import torch

from lens_core.datasets import load_scene
from lens_core.datasets.toyworld import make_scene
from lens_core.events import COMMON_FIELDS, EVENT_FIELDS, EVENTS_FILE, read_events
from lens_core.lens.pose_query import PoseQuery
from lens_core.nerf.checkpoint import load_checkpoint
from lens_core.pipeline import PipelineConfig, run_pipeline, scene_stage

PIPELINE_STAGES = ("nerf_train", "poses", "render", "train_regressor")
"""The farm's pipeline stages (services.contracts.PIPELINE_STAGES; lens_core tests import no farm code)."""


def test_micro_pipeline_hands_over_valid_data(tmp_path, capfd):
    torch.set_num_threads(1)
    world = make_scene("indoor", n_train=8, n_test=4, width=32, height=24, seed=3)
    scene, scene_record = scene_stage(world, tmp_path, progress=False)
    assert scene_record.numbers == {"train_frames": 8, "test_frames": 4}
    config = PipelineConfig(
        nerf_seconds=4.0, lens_preset="indoor", lens_overrides={"resolution": 8, "views_per_image": 2.0},
        regress_epochs=1, regress_steps_per_epoch=2, render_scale=0.5, progress=None,
    )
    report = run_pipeline(scene, tmp_path, config)
    # progress=None and stderr is not a terminal here (pytest captures it): no bar was drawn.
    err = capfd.readouterr().err
    assert "%|" not in err and "step/s" not in err and "it/s" not in err, err[-2000:]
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
    # 16 renders (above); 2 regressors x 1 epoch x 2 steps = 4 regressor steps.
    check_events_like_the_farms(tmp_path, views=16, regress_steps=4)


def check_events_like_the_farms(out, views: int, regress_steps: int) -> None:
    """events.jsonl of a run: the farm's event shape (GET /v1/jobs/{id}/events) and stage order, each stage running,
    its progress (monotone, complete), succeeded, its artifacts."""
    events = read_events(out / EVENTS_FILE)
    for event in events:
        assert set(event) == set(COMMON_FIELDS) | set(EVENT_FIELDS[event["type"]]), event
    assert [int(e["id"]) for e in events] == list(range(1, len(events) + 1))
    assert (events[0]["state"], events[-1]["state"]) == ("running", "succeeded")
    expected = [(kind, stage, state) for stage in PIPELINE_STAGES
                for kind, state in (("stage", "running"), ("stage", "succeeded"), ("artifacts", None))]
    assert [(e["type"], e["stage"], e.get("state")) for e in events[1:-1] if e["type"] != "progress"] == expected
    last = {}
    for stage in PIPELINE_STAGES:
        progress = [e for e in events if e["type"] == "progress" and e["stage"] == stage]
        assert progress and [e["done"] for e in progress] == sorted(e["done"] for e in progress)
        assert progress[-1]["done"] == progress[-1]["total"] > 0
        last[stage] = progress[-1]["total"]
    assert (last["poses"], last["render"], last["train_regressor"]) == (1, views, regress_steps)
    render = next(e for e in events if e["type"] == "artifacts" and e["stage"] == "render")
    assert render["views"] == views and {i["name"] for i in render["items"]} == {"dataset", "preview"}

