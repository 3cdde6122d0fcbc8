"""A tiny pipeline on a micro toy world: every stage hands valid data to the next, the plan printed before it
starts is right, step budgets are exact, and a loaded machine trains the same steps to the same figures."""

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from lens_core.datasets import load_scene
from lens_core.datasets.toyworld import make_scene
from lens_core.events import COMMON_FIELDS, EVENT_FIELDS, EVENTS_FILE, read_events
from lens_core.lens.pose_query import PoseQuery
from lens_core.nerf.checkpoint import load_checkpoint
from lens_core.pipeline import (
    DemoConfig,
    PipelineConfig,
    StageSpeeds,
    plan_pipeline,
    reference_speeds,
    run_demo,
)

PIPELINE_STAGES = ("nerf_train", "poses", "render", "train_regressor")
"""The pipeline's stages (lens_core.stage_graph, which the farm's pipeline job walks too), written out by hand."""
MICRO = PipelineConfig(
    nerf_steps=4, lens_preset="indoor", lens_overrides={"resolution": 8, "views_per_image": 2.0},
    regress_epochs=1, regress_steps_per_epoch=2, render_scale=0.5, progress=False,
)
MICRO_DEMO = DemoConfig(n_train=8, n_test=4, width=32, height=24, pipeline=dataclasses.replace(MICRO, lens_preset=None))


@pytest.fixture(scope="module")
def micro_demo(tmp_path_factory):
    """One micro demo on a quiet machine: (its folder, its report, what it said before starting)."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("quiet")
    said = []
    report = run_demo(dataclasses.replace(MICRO_DEMO, out=out), say=said.append)
    return out, report, said


def test_micro_pipeline_hands_over_valid_data(micro_demo):
    tmp_path, report, said = micro_demo
    assert [s.name for s in report.stages] == ["scene", "nerf", "lens", "render", "regress"]
    assert report.stages[0].numbers == {"train_frames": 8, "test_frames": 4}
    scene = load_scene(tmp_path / "scene")
    # The plan came before any stage, and plan.json holds the same numbers.
    assert said == [plan_pipeline(scene, dataclasses.replace(MICRO, lens_preset="indoor")).to_text()]
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert (plan["nerf_steps"], plan["virtual_views"], plan["render_size"]) == (4, 16, [12, 16])

    # Step budgets are exact: 4 NeRF-W steps; each regressor 1 epoch x 2 steps.
    numbers = {s.name: s.numbers for s in report.stages}
    assert numbers["nerf"]["steps"] == 4
    assert (numbers["regress"]["real_steps"], numbers["regress"]["lens_steps"]) == (2, 2)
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
    assert (numbers["render"]["width"], numbers["render"]["height"]) == (16, 12)
    # render -> regress: both regressors were evaluated on the 4 test frames.
    assert all(math.isfinite(numbers["regress"][k]) for k in ("real_median_m", "lens_median_m", "lens_median_deg"))
    assert (tmp_path / "error_cdf.png").stat().st_size > 0
    written = json.loads((tmp_path / "report.json").read_text())
    assert [s["name"] for s in written] == ["scene", "nerf", "lens", "render", "regress"]
    # 16 renders (above); 2 regressors x 1 epoch x 2 steps = 4 regressor steps; 4 NeRF-W steps.
    check_events_like_the_farms(tmp_path, views=16, regress_steps=4, nerf_steps=4)


def check_events_like_the_farms(out, views: int, regress_steps: int, nerf_steps: int) -> None:
    """events.jsonl of a demo: the farm's event shape (GET /v1/jobs/{id}/events) and stage order (the demo's
    `scene` first), each stage running, its progress (monotone, complete), succeeded, its artifacts."""
    stages = ("scene", *PIPELINE_STAGES)
    events = read_events(out / EVENTS_FILE)
    for event in events:
        assert set(event) == set(COMMON_FIELDS) | set(EVENT_FIELDS[event["type"]]), event
    assert [int(e["id"]) for e in events] == list(range(1, len(events) + 1))
    assert (events[0]["state"], events[-1]["state"]) == ("running", "succeeded")
    expected = [(kind, stage, state) for stage in stages
                for kind, state in (("stage", "running"), ("stage", "succeeded"), ("artifacts", None))]
    assert [(e["type"], e["stage"], e.get("state")) for e in events[1:-1] if e["type"] != "progress"] == expected
    last = {}
    for stage in stages:
        progress = [e for e in events if e["type"] == "progress" and e["stage"] == stage]
        assert progress and [e["done"] for e in progress] == sorted(e["done"] for e in progress)
        assert progress[-1]["done"] == progress[-1]["total"] > 0
        last[stage] = progress[-1]["total"]
    assert (last["scene"], last["nerf_train"], last["poses"]) == (1, nerf_steps, 1)
    assert (last["render"], last["train_regressor"]) == (views, regress_steps)
    render = next(e for e in events if e["type"] == "artifacts" and e["stage"] == "render")
    assert render["views"] == views and {i["name"] for i in render["items"]} == {"dataset", "preview"}


def test_plan_numbers_by_hand():
    scene = make_scene("indoor", n_train=8, n_test=4, width=32, height=24, seed=3)
    config = PipelineConfig(nerf_steps=50, nerf_downscale=2, lens_preset="indoor",
                            lens_overrides={"views_per_image": 2.0}, regress_epochs=3, regress_steps_per_epoch=4)
    speeds = StageSpeeds(nerf_seconds_per_step=0.5, render_rays_per_second=1000.0, regress_images_per_second=64.0)
    plan = plan_pipeline(scene, config, speeds)
    # NeRF: 32x24 images halved -> 16x12; 50 steps x 0.5 s = 25 s.
    assert (plan.train_frames, plan.test_frames, plan.nerf_image_size) == (8, 4, (12, 16))
    # LENS: 2 views x 8 training frames = 16 views at the regressor's 60x80 input (the cpu preset's),
    # 16 x 60 x 80 = 76,800 rays / 1000 rays/s = 76.8 s.
    assert (plan.virtual_views, plan.render_size, plan.render_rays) == (16, (60, 80), 76_800)
    # CoordiNet: 3 epochs x 4 steps = 12 steps of 16 images each, twice: 2 x 12 x 16 / 64 images/s = 6 s.
    assert (plan.regress_steps, plan.regress_batch_size, plan.regress_input_size) == (12, 16, (60, 80))
    assert (plan.regress_backbone, plan.regress_pretrained) == ("mobilenet_v2", True)
    assert plan.estimate_seconds == pytest.approx({"nerf": 25.0, "render": 76.8, "regress": 6.0, "total": 107.8})
    assert plan.to_text().splitlines() == [
        f"plan for {scene.name}: 8 training and 4 test frames",
        "  NeRF-W   fast preset, 50 steps on 16x12 images: about 25 s",
        "  LENS     16 virtual views rendered at 80x60 (76,800 rays): about 1.3 min",
        "  CoordiNet 2 x 12 steps of 16 images, mobilenet_v2 (ImageNet weights) at 80x60: about 6 s",
        "  total    about 1.8 min on 2 quiet CPU cores (a loaded machine takes longer but trains the same steps)",
    ]
    # A wall-time bound of 0.1 min caps the NeRF estimate at 6 s; an explicit render size wins over the default.
    bounded = plan_pipeline(scene, dataclasses.replace(config, nerf_max_minutes=0.1, render_size=(30, 40)), speeds)
    assert bounded.estimate_seconds["nerf"] == pytest.approx(6.0)
    assert (bounded.render_size, bounded.render_rays) == ((30, 40), 16 * 30 * 40)
    assert "stopping early after 0.1 min" in bounded.to_text()
    # The default speeds are the development machine's: 245 s for 601 fast steps, 4,000 render rays/s,
    # 110 MobileNetV2 images/s at 60x80, halved at twice the pixels.
    assert reference_speeds("fast", "mobilenet_v2", 2 * 4800) == StageSpeeds(245.0 / 601, 4000.0, 55.0)


def test_the_default_budgets_are_steps_and_render_at_the_regressor_s_size(shared_data):
    demo = DemoConfig().pipeline
    assert (demo.nerf_steps, demo.nerf_max_minutes, demo.render_size, demo.render_scale) == (600, None, None, None)
    assert demo.nerf_config().train.iterations == 600 and demo.nerf_config().train.max_seconds is None
    assert demo.regress_config().train.max_seconds is None
    seven = load_scene(shared_data / "7scenes-redkitchen-subset")
    plan = plan_pipeline(seven, PipelineConfig())
    # lens pipeline on the 7-Scenes subset: 10 views x 144 training frames = 1,440 views, at 80x60, not 640x480.
    assert (plan.virtual_views, plan.render_size, plan.render_rays) == (1440, (60, 80), 1440 * 60 * 80)
    with pytest.raises(ValueError, match="render_size and render_scale: give one of them"):
        PipelineConfig(render_size=(60, 80), render_scale=0.5)
    with pytest.raises(ValueError, match="PipelineConfig.nerf_steps: must be positive"):
        PipelineConfig(nerf_steps=0)


def busy_loops(count: int) -> list[subprocess.Popen]:
    """Processes that keep a core each fully busy until killed."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]


def comparable(report) -> dict:
    """Every stage's figures except the ones that measure time."""
    timed = {"train_rays_per_s"}
    return {s.name: {k: v for k, v in s.numbers.items() if k not in timed} for s in report.stages}


@pytest.mark.slow
@pytest.mark.timeout(1800)  # the loaded run is slower by design; on a quiet 2-core machine both take about a minute
def test_a_loaded_machine_trains_the_same_steps_to_the_same_figures(micro_demo, tmp_path):
    _, quiet, _ = micro_demo
    loops = busy_loops(2)  # both cores of the development machine
    try:
        loaded = run_demo(dataclasses.replace(MICRO_DEMO, out=tmp_path / "loaded"))
    finally:
        for process in loops:
            process.kill()
            process.wait()
    assert comparable(loaded) == comparable(quiet)
    assert comparable(quiet)["nerf"]["steps"] == 4
    assert (comparable(quiet)["regress"]["real_steps"], comparable(quiet)["regress"]["lens_steps"]) == (2, 2)


def test_active_plan_numbers_by_hand():
    scene = make_scene("indoor", n_train=8, n_test=4, width=32, height=24, seed=3)
    config = PipelineConfig(nerf_steps=50, nerf_downscale=2, lens_preset="indoor", placement="active",
                            lens_overrides={"views_per_image": 2.0}, regress_epochs=3, regress_steps_per_epoch=4)
    speeds = StageSpeeds(nerf_seconds_per_step=0.5, render_rays_per_second=1000.0, regress_images_per_second=64.0)
    plan = plan_pipeline(scene, config, speeds)
    # 16 views in 3 rounds of 8, 4, 4 from a pool of 4 x 16 = 64: rounds 1 and 2 score 64 - 8 = 56 and 64 - 12 = 52
    # candidates at half the 60x80 view size, 30 x 40 = 1,200 rays each: 108 x 1,200 = 129,600 rays.
    assert (plan.placement, plan.scorer_regressors, plan.scorer_steps, plan.score_rays) == ("active", 2, 12, 129_600)
    # render: (76,800 views + 129,600 cheap) / 1000 = 206.4 s; regress: (2 x 12 + 2 scorers x 12) x 16 / 64 = 12 s.
    assert plan.estimate_seconds == pytest.approx({"nerf": 25.0, "render": 206.4, "regress": 12.0, "total": 243.4})
    assert ("  active   placed in rounds: 2 scoring regressor(s) of 12 steps, 129,600 rays of cheap candidate "
            "renders (in the estimates above)") in plan.to_text().splitlines()
    with pytest.raises(ValueError, match="placement: must be one of uniform, active, got 'greedy'"):
        PipelineConfig(placement="greedy")


def test_micro_pipeline_with_active_placement(tmp_path):
    torch.set_num_threads(1)
    scene = make_scene("indoor", n_train=8, n_test=4, width=32, height=24, seed=0)
    config = dataclasses.replace(MICRO, placement="active",
                                 active=dataclasses.replace(MICRO.active, rounds=2, pool_factor=2.0))
    from lens_core.pipeline import run_pipeline

    report = run_pipeline(scene, tmp_path, config)
    numbers = {s.name: s.numbers for s in report.stages}
    # 2 views x 8 frames = 16 from a pool of 32, in 2 rounds; all 16 written by the render stage.
    assert (numbers["lens"]["virtual_cameras"], numbers["lens"]["rounds"], numbers["lens"]["pool"]) == (16, 2, 32)
    assert numbers["render"]["views"] == 16
    views = load_scene(tmp_path / "lens_views")
    assert len(views) == 16 and views.image(0).shape == (12, 16, 3)
    summary = json.loads((tmp_path / "poses" / "summary.json").read_text())
    assert summary["placement"] == "active" and summary["round_sizes"] == [8, 8]
    assert [r["candidates"] for r in summary["score_rounds"]] == [32 - 8]
    # The round's scorer trained 2 steps (the regressors' budget) and left its checkpoint.
    assert summary["score_rounds"][0]["steps"] == 2 and (tmp_path / "poses" / "scorers" / "round1-0").is_dir()
    assert numbers["regress"]["lens_steps"] == 2
