"""Active LENS end to end (issue #20): the round scorer renders, trains CoordiNet and scores, on a small toy world."""

import numpy as np
import pytest

from lens_core.active_lens import plan_active_views, query_subset, translation_spread
from lens_core.datasets.toyworld import make_world
from lens_core.lens import build_density_volume, lens_preset
from lens_core.lens.active import ActivePlacementConfig
from lens_core.regress.config import regress_preset


def test_translation_spread_by_hand():
    # Two members: (0, 0, 0) and (2, 0, 0) for candidate 0 -> mean (1, 0, 0), squared distances 1 and 1 -> 1.
    # Candidate 1: both at (5, 5, 5) -> 0.
    members = np.array([[[0.0, 0, 0], [5, 5, 5]], [[2.0, 0, 0], [5, 5, 5]]])  # (K=2, M=2, 3)
    np.testing.assert_allclose(translation_spread(members), [1.0, 0.0])


@pytest.fixture(scope="module")
def world():
    return make_world("indoor", n_train=12, n_test=6, width=32, height=24, seed=0)


@pytest.mark.parametrize("score", ["covariance", "ensemble"])
def test_active_plan_scores_every_free_candidate_and_renders_each_view_once(world, tmp_path, score):
    scene = world.scene()
    train = scene.indices("train")
    config = lens_preset("indoor", views_per_image=2.0, resolution=16)
    volume = build_density_volume(world.sigma_fn, scene.camera_centres[train], config.volume, scene.metric_scale,
                                  progress=False)
    rendered = []

    def render(query):  # the toy world's exact renderer, counting what it is asked for
        rendered.append([(k.width, k.height) for k in query.intrinsics])
        return np.stack([world.render(p, k).rgb for p, k in zip(query.poses, query.intrinsics, strict=True)])

    active = ActivePlacementConfig(rounds=3, pool_factor=3.0, score=score, ensemble_size=2, scorer_steps=2)
    regress = regress_preset("cpu").replace(train={"epochs": 1, "steps_per_epoch": 2, "seed": 0})
    result = plan_active_views(scene, volume, config, active, regress, render, (16, 12), tmp_path, seed=0)
    # n = 2 x 12 = 24 views from a pool of 3 x 24 = 72, in rounds of 12, 6, 6.
    assert len(result.plan.query) == 24 and len(result.placement.pool) == 72
    assert [len(r.chosen) for r in result.placement.rounds] == [12, 6, 6]
    assert result.plan.query.names[0] == "virtual/000000.png" and result.plan.query.names[-1] == "virtual/000023.png"
    np.testing.assert_array_equal(result.plan.query.poses, result.placement.pool.poses[result.placement.pool_indices])
    # Each scoring round: one cheap render of every free candidate at 0.5 x (16, 12) = (8, 6); views at (16, 12).
    cheap = [sizes for sizes in rendered if sizes[0] == (8, 6)]
    assert [len(sizes) for sizes in cheap] == [72 - 12, 72 - 18]
    images = result.images()
    assert images.shape == (24, 12, 16, 3)
    full = sum(len(sizes) for sizes in rendered if sizes[0] == (16, 12))
    assert full == 24  # every view rendered once at full size, though rounds 1 and 2 trained on the earlier ones
    records = result.scorer.records
    assert [r.synthetic_images for r in records] == [12, 18] and all(r.steps == 2 for r in records)
    assert all(r.members == (2 if score == "ensemble" else 1) for r in records)
    assert all(-1 <= r.spearman_covariance <= 1 for r in records)
    assert all((r.spearman_ensemble is None) == (score == "covariance") for r in records)
    # The scorers' checkpoints: one folder per round and member.
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        f"round{r}-{m}" for r in (1, 2) for m in range(2 if score == "ensemble" else 1))
    summary = result.summary()
    assert summary["placement"] == "active" and summary["round_sizes"] == [12, 6, 6]


def test_query_subset_keeps_order_and_resizes(world):
    scene = world.scene()
    from lens_core.lens import plan_virtual_views

    plan = plan_virtual_views(scene, None, lens_preset("indoor", views_per_image=1.0, density_pruning=False))
    part = query_subset(plan.query, np.array([3, 1]), (8, 6))
    assert part.names == (plan.query.names[3], plan.query.names[1])
    np.testing.assert_array_equal(part.poses, plan.query.poses[[3, 1]])
    assert (part.intrinsics[0].width, part.intrinsics[0].height) == (8, 6)
