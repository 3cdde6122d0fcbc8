"""Active LENS: the view budget spent in rounds, each where the regressor is least sure (beyond the paper).

LENS sec. 3.3 spreads its n virtual cameras uniformly over the free space, whether or not the regressor
needs them there. Here a candidate pool keeps every LENS constraint: the pruned grid (d_sigma, d_max)
refined until pool_factor x n candidates survive, pool_factor x n of them spread evenly
(`select_uniform`), each oriented like its nearest training camera with the sec. 3.3 jitter. Round 0
takes a uniform share of the pool, the paper's layout at a lower ratio; every later round asks
`score_fn(round, chosen, remaining)` for the regressor's uncertainty at each remaining candidate and takes
the most uncertain ones greedily, skipping a candidate within `spread` pool spacings of one taken in the
same round, so that a round does not pile its views onto one spot. What the score is (the regressor's
predicted covariance, an ensemble's disagreement) and how candidates are rendered for it is the caller's
(lens_core.active_lens); this module only places.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from lens_core.cameras import camera_centres, check_poses
from lens_core.lens.virtual_cameras import (
    CameraPlane,
    VirtualCameraConfig,
    VirtualCameraError,
    VirtualCameras,
    estimate_up,
    fit_camera_plane,
    orient_virtual_cameras,
    place_virtual_cameras,
    select_uniform,
    virtual_camera_count,
)
from lens_core.lens.volume import DensityVolume, camera_box, grow_box
from lens_core.stopping import StopFn, stop_if_asked

SCORES = ("covariance", "ensemble")

ScoreFn = Callable[[int, np.ndarray, np.ndarray], np.ndarray]
"""score_fn(round, chosen, remaining) -> (len(remaining),) uncertainty, higher = less sure; `chosen` and
`remaining` are pool indices (every camera taken in the rounds before, every one not yet taken)."""


@dataclass(frozen=True)
class ActivePlacementConfig:
    """Uncertainty-guided placement ("active LENS"): rounds, pool and score."""

    rounds: int = 3
    """Rounds the n views are spent in; 1 is the paper's uniform layout drawn from the pool."""
    first_round_share: float = 0.5
    """Share of the n views placed uniformly in round 0; the rest is split evenly over the later rounds."""
    pool_factor: float = 4.0
    """The candidate pool holds pool_factor x n cameras (the grid is refined until that many survive pruning)."""
    spread: float = 1.5
    """Within one round, a candidate closer than spread x the pool's median neighbour distance to a camera
    already taken that round is skipped (taken only if the round would otherwise fall short)."""
    score: str = "covariance"
    """"covariance": the trace of the regressor's own predicted translation covariance on the candidate's
    low-resolution render (one regressor per round); "ensemble": the spread of the translations that
    `ensemble_size` regressors, trained with different seeds, predict for it."""
    ensemble_size: int = 3
    """Regressors per round for the "ensemble" score."""
    score_scale: float = 0.5
    """Candidates are scored on renders at this fraction of the views' width and height (cheap)."""
    scorer_steps: int | None = None
    """Optimiser steps of each round's scoring regressor; None: the final regressor's budget."""

    def __post_init__(self) -> None:
        if int(self.rounds) != self.rounds or self.rounds < 1:
            raise ValueError(f"rounds: must be a positive integer, got {self.rounds!r}")
        if not 0 < self.first_round_share <= 1:
            raise ValueError(f"first_round_share: must be in (0, 1], got {self.first_round_share!r}")
        if not (np.isfinite(self.pool_factor) and self.pool_factor >= 1):
            raise ValueError(f"pool_factor: must be >= 1 and finite, got {self.pool_factor!r}")
        if not (np.isfinite(self.spread) and self.spread >= 0):
            raise ValueError(f"spread: must be >= 0 and finite, got {self.spread!r}")
        if self.score not in SCORES:
            raise ValueError(f"score: must be one of {', '.join(SCORES)}, got {self.score!r}")
        if int(self.ensemble_size) != self.ensemble_size or self.ensemble_size < (2 if self.score == "ensemble"
                                                                                  else 1):
            raise ValueError(f"ensemble_size: must be an integer >= 2 for the ensemble score, got "
                             f"{self.ensemble_size!r}")
        if not 0 < self.score_scale <= 1:
            raise ValueError(f"score_scale: must be in (0, 1], got {self.score_scale!r}")
        if self.scorer_steps is not None and (int(self.scorer_steps) != self.scorer_steps or self.scorer_steps < 1):
            raise ValueError(f"scorer_steps: must be a positive integer or None, got {self.scorer_steps!r}")


@dataclass(frozen=True, eq=False)
class CandidatePool:
    """Every camera active placement may choose from, placed and oriented once."""

    positions: np.ndarray
    """(M, 3) centres, scene coordinates."""
    poses: np.ndarray
    """(M, 4, 4) camera-to-world, OpenCV axes: the nearest training rotation, perturbed."""
    nearest_train: np.ndarray
    """(M,) index of the training camera whose rotation was copied."""
    perturbation_rad: np.ndarray
    """(M, 3) the perturbation angles (orient_virtual_cameras)."""
    cells: np.ndarray
    """(M, D) grid cells of the candidates (for the uniform round)."""
    neighbour_distance: float
    """Median distance from a candidate to its nearest other candidate, scene units."""
    grid_ratio: float
    spacing: float
    candidate_count: int
    """Survivors of pruning on the pool's grid (>= M)."""
    iterations: int
    box: np.ndarray
    """(2, 3) B+."""
    plane: CameraPlane | None
    """The candidate plane (2D layout) or None (3D layout)."""
    density_pruned: bool
    """Whether the density volume pruned the candidates."""

    def __len__(self) -> int:
        return self.positions.shape[0]


@dataclass(frozen=True, eq=False)
class ActiveRound:
    """One round of placement."""

    index: int
    chosen: np.ndarray
    """(k,) pool indices taken this round, in the order taken."""
    scores: np.ndarray | None
    """(len(remaining),) the scores of every candidate still free at the round's start (None in round 0)."""
    remaining: np.ndarray | None
    """(len(remaining),) those candidates' pool indices (None in round 0)."""


@dataclass(frozen=True, eq=False)
class ActivePlacement:
    """The outcome of `place_active_cameras`."""

    cameras: VirtualCameras
    """The n chosen cameras, in the order taken (round 0 first)."""
    pool: CandidatePool
    pool_indices: np.ndarray
    """(n,) pool index of each chosen camera."""
    rounds: tuple[ActiveRound, ...]

    @property
    def round_of_camera(self) -> np.ndarray:
        """(n,) the round each camera was taken in."""
        return np.concatenate([np.full(len(r.chosen), r.index, dtype=np.int64) for r in self.rounds])

    def summary(self) -> dict:
        return {"rounds": len(self.rounds), "round_sizes": [int(len(r.chosen)) for r in self.rounds],
                "pool_size": len(self.pool), "pool_neighbour_distance": self.pool.neighbour_distance}


def round_sizes(count: int, config: ActivePlacementConfig) -> list[int]:
    """Views per round: round 0 takes round(first_round_share x n) (at least 1), the rest is split evenly, the
    earlier rounds taking the remainder; with 1 round, all n. E.g. n = 600, 3 rounds, share 0.5: 300, 150, 150."""
    if config.rounds == 1:
        return [count]
    first = min(count, max(1, int(round(config.first_round_share * count))))
    rest = count - first
    later = config.rounds - 1
    return [first] + [rest // later + (1 if k < rest % later else 0) for k in range(later)]


def candidate_pool(train_poses: np.ndarray, density_volume: DensityVolume | None, config: VirtualCameraConfig,
                   count: int, active: ActivePlacementConfig, seed: int = 0, metric_scale: float | None = None,
                   should_stop: StopFn | None = None) -> CandidatePool:
    """pool_factor x n candidates under every LENS constraint (sec. 3.3), oriented once.

    The selection and orientation streams are generate_virtual_cameras' (spawned from `seed`), so with
    pool_factor = 1 the pool is exactly the uniform layout's cameras."""
    try:
        train_poses = check_poses(train_poses, "train_poses")
    except ValueError as exc:
        raise VirtualCameraError(str(exc)) from None
    centres = camera_centres(train_poses)
    plane = fit_camera_plane(centres, estimate_up(train_poses)) if config.grid_dimensions == 2 else None
    use_density = density_volume is not None and config.density_pruning
    selection_rng, rotation_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    size = max(count, int(np.ceil(active.pool_factor * count)))
    placed = place_virtual_cameras(centres, size, config, density_volume.points if use_density else None,
                                   selection_rng, metric_scale, plane, should_stop)
    poses, angles = orient_virtual_cameras(placed.positions, train_poses, placed.nearest_train,
                                           config.rotation_range_deg, rotation_rng)
    if len(placed.positions) > 1:
        distance, _ = cKDTree(placed.positions).query(placed.positions, k=2)  # (M, 2): self, nearest other
        neighbour = float(np.median(distance[:, 1]))
    else:
        neighbour = 0.0
    return CandidatePool(positions=placed.positions, poses=poses, nearest_train=placed.nearest_train,
                         perturbation_rad=angles, cells=placed.cells, neighbour_distance=neighbour,
                         grid_ratio=placed.grid.ratio, spacing=placed.grid.spacing,
                         candidate_count=placed.candidate_count, iterations=placed.iterations,
                         box=grow_box(camera_box(centres), config.scene_distances(metric_scale).margin), plane=plane,
                         density_pruned=use_density)


def select_uncertain(positions: np.ndarray, scores: np.ndarray, count: int, radius: float) -> np.ndarray:
    """`count` of the (M, 3) candidates, most uncertain first, none within `radius` of one taken before it.

    Greedy: walk the candidates by descending score (ties by index), take one unless it is closer than
    `radius` to one already taken; when the walk ends short of `count`, the skipped ones are taken in the
    same order. Returns row indices in the order taken."""
    positions, scores = np.asarray(positions, dtype=np.float64), np.asarray(scores, dtype=np.float64)
    if scores.shape != (positions.shape[0],):
        raise ValueError(f"scores: expected ({positions.shape[0]},), got {scores.shape}")
    if not np.all(np.isfinite(scores)):
        raise ValueError("scores: must be finite")
    if count > len(scores):
        raise ValueError(f"select_uncertain: asked for {count} of {len(scores)} candidates")
    order = np.lexsort((np.arange(len(scores)), -scores))  # descending score, then index
    taken: list[int] = []
    skipped: list[int] = []
    for row in order:
        if len(taken) == count:
            break
        if radius > 0 and taken:
            nearest = np.min(np.linalg.norm(positions[taken] - positions[row], axis=1))
            if nearest < radius:
                skipped.append(int(row))
                continue
        taken.append(int(row))
    taken += skipped[:count - len(taken)]
    return np.asarray(taken, dtype=np.int64)


def place_active_cameras(pool: CandidatePool, count: int, active: ActivePlacementConfig, score_fn: ScoreFn,
                         seed: int = 0, should_stop: StopFn | None = None) -> tuple[np.ndarray, tuple[ActiveRound,
                                                                                                     ...]]:
    """The rounds: (n,) pool indices in the order taken, and each round's record.

    Round 0 draws its share uniformly over the pool (`select_uniform` on the pool's grid cells, its own stream
    spawned from `seed`); round r >= 1 scores every free candidate with score_fn(r, chosen, remaining) and takes
    `select_uncertain` of them. `should_stop()` is asked before every round (lens_core.stopping.Stopped)."""
    if count > len(pool):
        raise VirtualCameraError(f"active placement: n={count} is more than the pool's {len(pool)} candidates")
    sizes = round_sizes(count, active)
    first_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[3])
    first = np.sort(select_uniform(pool.cells, sizes[0], first_rng))
    rounds = [ActiveRound(0, first, None, None)]
    taken = np.zeros(len(pool), dtype=bool)
    taken[first] = True
    radius = active.spread * pool.neighbour_distance
    for index, size in enumerate(sizes[1:], start=1):
        stop_if_asked(should_stop, f"active placement (round {index + 1})")
        chosen = np.concatenate([r.chosen for r in rounds])
        remaining = np.flatnonzero(~taken)
        scores = np.asarray(score_fn(index, chosen, remaining), dtype=np.float64)
        if scores.shape != remaining.shape:
            raise ValueError(f"score_fn: round {index} returned shape {scores.shape} for {len(remaining)} candidates")
        picked = remaining[select_uncertain(pool.positions[remaining], scores, size, radius)]
        taken[picked] = True
        rounds.append(ActiveRound(index, picked, scores, remaining))
    return np.concatenate([r.chosen for r in rounds]), tuple(rounds)


def generate_active_cameras(train_poses: np.ndarray, density_volume: DensityVolume | None,
                            config: VirtualCameraConfig, active: ActivePlacementConfig,
                            score_fn_for_pool: Callable[[CandidatePool], ScoreFn], n: int | None = None,
                            seed: int = 0, metric_scale: float | None = None,
                            should_stop: StopFn | None = None) -> ActivePlacement:
    """n virtual cameras for the (N, 4, 4) training poses, placed in rounds where the regressor is least sure.

    The counterpart of `generate_virtual_cameras` (same arguments, same constraints); score_fn_for_pool(pool)
    returns the round scorer (it sees the pool first, to render its candidates)."""
    if density_volume is not None and density_volume.metric_scale != metric_scale:
        raise VirtualCameraError(
            f"metric_scale={metric_scale} differs from the density volume's {density_volume.metric_scale}")
    count = virtual_camera_count(len(train_poses), config.views_per_image) if n is None else n
    pool = candidate_pool(train_poses, density_volume, config, count, active, seed, metric_scale, should_stop)
    chosen, rounds = place_active_cameras(pool, count, active, score_fn_for_pool(pool), seed, should_stop)
    cameras = VirtualCameras(
        positions=pool.positions[chosen], poses=pool.poses[chosen], nearest_train=pool.nearest_train[chosen],
        perturbation_rad=pool.perturbation_rad[chosen], grid_ratio=pool.grid_ratio, spacing=pool.spacing,
        candidate_count=pool.candidate_count, iterations=pool.iterations, box=pool.box, plane=pool.plane,
        density_pruned=pool.density_pruned, seed=seed)
    return ActivePlacement(cameras=cameras, pool=pool, pool_indices=chosen, rounds=rounds)
