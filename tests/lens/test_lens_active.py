"""Active LENS placement (issue #20): round sizes, the greedy uncertain pick, the rounds, and the LENS constraints."""

import numpy as np
import pytest
from lens_analytic import AnalyticField, min_distances

from lens_core.cameras import look_at
from lens_core.lens import DensityVolumeConfig, VirtualCameraConfig, build_density_volume, generate_virtual_cameras
from lens_core.lens.active import (
    ActivePlacementConfig,
    candidate_pool,
    generate_active_cameras,
    place_active_cameras,
    round_sizes,
    select_uncertain,
)
from lens_core.lens.virtual_cameras import VirtualCameraError


def ring_rig(count: int = 12, radius: float = 3.0) -> np.ndarray:
    """Cameras on a horizontal circle at height 1.5 looking at its centre."""
    angles = np.linspace(0, 2 * np.pi, count, endpoint=False)
    centres = np.column_stack([radius * np.cos(angles), radius * np.sin(angles), np.full(count, 1.5)])
    return np.stack([look_at(c, [0, 0, 1.5], up=[0, 0, 1]) for c in centres])


SPHERE = AnalyticField(np.array([[0.0, 0.0, 1.5]]), np.array([2.5]), np.zeros((0, 3)), np.zeros((0, 3)))
CONFIG = VirtualCameraConfig(grid_dimensions=2, max_train_distance=3.0, min_density_distance=0.3)


def sphere_volume(poses):
    return build_density_volume(SPHERE.sigma_fn, poses[:, :3, 3], DensityVolumeConfig(resolution=16), None, False)


def test_round_sizes_by_hand():
    # n = 600, share 0.5: round 0 takes 300, the other 300 split over 2 rounds.
    assert round_sizes(600, ActivePlacementConfig(rounds=3)) == [300, 150, 150]
    # n = 7: round(3.5) = 4 (half to even), 3 left over 2 rounds: the earlier one takes the remainder.
    assert round_sizes(7, ActivePlacementConfig(rounds=3)) == [4, 2, 1]
    assert round_sizes(10, ActivePlacementConfig(rounds=1)) == [10]
    # share 0.2 of 10 = 2, then 8 over 4 rounds.
    assert round_sizes(10, ActivePlacementConfig(rounds=5, first_round_share=0.2)) == [2, 2, 2, 2, 2]


def test_select_uncertain_by_hand():
    positions = np.column_stack([np.arange(6.0), np.zeros(6), np.zeros(6)])  # x = 0..5
    scores = np.array([5.0, 4, 3, 2, 1, 0])
    # radius 1.5: 0 taken; 1 is 1 from 0, skipped; 2 taken; 3 skipped; 4 taken.
    assert select_uncertain(positions, scores, 3, 1.5).tolist() == [0, 2, 4]
    # a fourth: 5 is 1 from 4, skipped; the walk ends with 3, so the first skipped one (1) is taken.
    assert select_uncertain(positions, scores, 4, 1.5).tolist() == [0, 2, 4, 1]
    # radius 0: plain top-k; ties go to the lower index.
    assert select_uncertain(positions, np.array([1.0, 3, 3, 0, 0, 0]), 3, 0.0).tolist() == [1, 2, 0]
    with pytest.raises(ValueError, match="scores: must be finite"):
        select_uncertain(positions, np.array([1.0, np.nan, 0, 0, 0, 0]), 1, 0.0)
    with pytest.raises(ValueError, match="asked for 7 of 6"):
        select_uncertain(positions, scores, 7, 0.0)


def test_one_round_from_a_pool_of_n_is_the_papers_uniform_layout():
    poses = ring_rig()
    volume = sphere_volume(poses)
    uniform = generate_virtual_cameras(poses, volume, CONFIG, n=40, seed=3)
    active = generate_active_cameras(poses, volume, CONFIG, ActivePlacementConfig(rounds=1, pool_factor=1.0),
                                     lambda pool: lambda *args: pytest.fail("one round never scores"), n=40,
                                     seed=3)
    np.testing.assert_array_equal(active.cameras.poses, uniform.poses)
    np.testing.assert_array_equal(active.cameras.nearest_train, uniform.nearest_train)
    assert active.cameras.density_pruned and len(active.rounds) == 1


def test_rounds_take_the_most_uncertain_candidates_and_keep_every_lens_constraint():
    poses = ring_rig()
    volume = sphere_volume(poses)
    config = ActivePlacementConfig(rounds=3, pool_factor=4.0, spread=0.0)
    seen = []

    def score_fn_for_pool(pool):
        def score(round_index, chosen, remaining):
            seen.append((round_index, len(chosen), len(remaining)))
            return pool.positions[remaining, 0]  # "unsure" where x is large
        return score

    placed = generate_active_cameras(poses, volume, CONFIG, config, score_fn_for_pool, n=40, seed=0)
    pool = placed.pool
    # pool 4 x 40 = 160; rounds of 20, 10, 10; round 1 scores 160 - 20, round 2 160 - 30.
    assert len(pool) == 160 and [len(r.chosen) for r in placed.rounds] == [20, 10, 10]
    assert seen == [(1, 20, 140), (2, 30, 130)]
    assert len(np.unique(placed.pool_indices)) == 40
    assert placed.round_of_camera.tolist() == [0] * 20 + [1] * 10 + [2] * 10
    # Round 1 (spread 0) takes exactly the 10 free candidates of largest x.
    free = placed.rounds[1].remaining
    top = free[np.argsort(-pool.positions[free, 0], kind="stable")[:10]]
    assert set(placed.rounds[1].chosen.tolist()) == set(top.tolist())
    # Every camera keeps d_sigma from the dense points and d_max to a training camera (LENS sec. 3.3).
    positions = placed.cameras.positions
    assert np.all(min_distances(positions, volume.points) >= 0.3)
    assert np.all(min_distances(positions, poses[:, :3, 3]) <= 3.0 + 1e-9)
    np.testing.assert_array_equal(placed.cameras.positions, pool.positions[placed.pool_indices])


def test_a_spread_keeps_a_round_off_one_spot():
    poses = ring_rig()
    volume = sphere_volume(poses)
    config = ActivePlacementConfig(rounds=2, pool_factor=4.0, spread=1.5)
    placed = generate_active_cameras(poses, volume, CONFIG, config,
                                     lambda pool: lambda r, chosen, remaining: pool.positions[remaining, 0], n=40,
                                     seed=0)
    picked = placed.pool.positions[placed.rounds[1].chosen]
    radius = 1.5 * placed.pool.neighbour_distance
    gaps = np.array([np.min(np.linalg.norm(np.delete(picked, i, axis=0) - p, axis=1)) for i, p in enumerate(picked)])
    # 20 candidates over a ring of 160: enough room, so no two of the round are closer than the radius.
    assert np.all(gaps >= radius - 1e-9)


def test_bad_scores_and_configs_say_what_is_wrong():
    poses = ring_rig()
    pool = candidate_pool(poses, sphere_volume(poses), CONFIG, 20, ActivePlacementConfig())
    with pytest.raises(ValueError, match="score_fn: round 1 returned shape"):
        place_active_cameras(pool, 20, ActivePlacementConfig(rounds=2), lambda r, c, rem: np.zeros(3))
    with pytest.raises(VirtualCameraError, match="n=500 is more than the pool's 80"):
        place_active_cameras(pool, 500, ActivePlacementConfig(rounds=2), lambda r, c, rem: np.zeros(len(rem)))
    for field, value, message in (("rounds", 0, "rounds: must be a positive integer"),
                                  ("score", "entropy", "score: must be one of covariance, ensemble"),
                                  ("first_round_share", 0.0, r"first_round_share: must be in \(0, 1\]"),
                                  ("pool_factor", 0.5, "pool_factor: must be >= 1"),
                                  ("scorer_steps", 0, "scorer_steps: must be a positive integer")):
        with pytest.raises(ValueError, match=message):
            ActivePlacementConfig(**{field: value})
    with pytest.raises(ValueError, match="ensemble_size: must be an integer >= 2"):
        ActivePlacementConfig(score="ensemble", ensemble_size=1)
