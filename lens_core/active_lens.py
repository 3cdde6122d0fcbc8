"""Active LENS end to end: the round scorer that renders candidates and asks CoordiNet how sure it is.

lens_core.lens.active places; this module supplies its score: in round r it renders the views chosen so far
at the views' size (kept, so the final dataset reuses them), trains CoordiNet on the real frames plus those
views, renders every free candidate at `score_scale` of that size (the cheap render) and scores it with the
regressor's own predicted translation covariance (trace, scene units squared) or, for the "ensemble"
score, with the spread of the translations `ensemble_size` regressors of different seeds predict
(mean squared distance to their mean). Each round also records how well both agree with the regressor's
true error on those renders (a candidate's pose is known: it was placed), Spearman's rho, so that the
choice of score rests on a measurement. Rendering is a callback (`RenderFn`), so a NeRF-W on any device or
an exact renderer (the toy world's oracle) plugs in.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from lens_core.datasets import Scene
from lens_core.datasets.images import ImageArray
from lens_core.lens.active import ActivePlacement, ActivePlacementConfig, CandidatePool, generate_active_cameras
from lens_core.lens.plan import VIRTUAL_NAME, LensPlan, virtual_query
from lens_core.lens.pose_query import PoseQuery
from lens_core.lens.presets import LensConfig
from lens_core.lens.virtual_cameras import VirtualCameraError, virtual_camera_count
from lens_core.lens.volume import DensityVolume
from lens_core.regress.config import RegressConfig
from lens_core.regress.evaluate import PoseEstimate
from lens_core.regress.train import train_regressor
from lens_core.stopping import StopFn

RenderFn = Callable[[PoseQuery], np.ndarray]
"""render(query) -> (len(query), H, W, 3) float32 in [0, 1], at the query's intrinsics."""


def views_scene(query: PoseQuery, images: np.ndarray, name: str) -> Scene:
    """Rendered views as a training-only Scene (what train_regressor takes as synthetic data)."""
    return Scene(name=name, poses=query.poses, intrinsics=query.intrinsics, split=("train",) * len(query),
                 images=ImageArray(images), image_names=query.names, source_format="lens",
                 metric_scale=query.metric_scale)


def query_subset(query: PoseQuery, indices: np.ndarray, size: tuple[int, int] | None = None) -> PoseQuery:
    """The views at `indices`, in that order; size (width, height) resizes their intrinsics."""
    indices = np.asarray(indices, dtype=np.int64)
    intrinsics = tuple(query.intrinsics[int(i)] for i in indices)
    if size is not None:
        intrinsics = tuple(k.resized(*size) for k in intrinsics)
    return dataclasses.replace(query, names=tuple(query.names[int(i)] for i in indices), poses=query.poses[indices],
                               intrinsics=intrinsics, appearance=tuple(query.appearance[int(i)] for i in indices))


def translation_spread(translations: np.ndarray) -> np.ndarray:
    """(K, M, 3) K members' translations -> (M,) mean squared distance to the members' mean (the trace of
    their covariance, divided by K)."""
    mean = translations.mean(axis=0, keepdims=True)  # (1, M, 3)
    return ((translations - mean) ** 2).sum(axis=-1).mean(axis=0)


def covariance_score(estimate: PoseEstimate) -> np.ndarray:
    """(M,) trace of the predicted translation covariance, scene units squared."""
    return np.trace(estimate.covariance[:, :3, :3], axis1=-2, axis2=-1)


@dataclass(frozen=True)
class RoundScores:
    """What one scoring round did and how well its scores predicted the true error."""

    round: int
    real_images: int
    synthetic_images: int
    """Views the round's regressor(s) trained on beside the real frames."""
    members: int
    steps: int
    """Optimiser steps of each member."""
    candidates: int
    """Free candidates scored."""
    score: str
    median_true_error_m: float
    """Median translation error of the (first) regressor on the candidates' cheap renders."""
    spearman_covariance: float
    """Spearman's rho between the covariance score and the true translation error."""
    spearman_ensemble: float | None
    """The same for the ensemble spread (None with one member)."""
    seconds: float


class RegressorScorer:
    """The `score_fn_for_pool` of lens_core.lens.active.generate_active_cameras, backed by CoordiNet."""

    def __init__(self, real: Scene, query: PoseQuery, render: RenderFn, config: RegressConfig,
                 active: ActivePlacementConfig, view_size: tuple[int, int], folder: str | Path, steps: int,
                 device: str | None = None, log: Callable[[str], None] | None = None) -> None:
        """query: the pool's pose query (one view per pool candidate); view_size: (width, height) of the views;
        config: the final regressor's; steps: each scorer's optimiser steps; folder: scorer checkpoints."""
        self.real, self.query, self.render, self.active = real, query, render, active
        self.view_size = view_size
        self.score_size = (max(1, round(view_size[0] * active.score_scale)),
                           max(1, round(view_size[1] * active.score_scale)))
        self.config = config.replace(train={"epochs": 1, "steps_per_epoch": steps})
        self.folder, self.device, self.log = Path(folder), device, log or (lambda message: None)
        self.rendered: dict[int, np.ndarray] = {}
        self.records: list[RoundScores] = []

    def views(self, indices: np.ndarray) -> np.ndarray:
        """(k, H, W, 3) renders of the pool views at `indices` at the views' size (rendered once, then kept)."""
        missing = [int(i) for i in indices if int(i) not in self.rendered]
        if missing:
            images = self.render(query_subset(self.query, np.asarray(missing), self.view_size))
            self.rendered.update(zip(missing, images, strict=True))
        return np.stack([self.rendered[int(i)] for i in indices])

    def __call__(self, round_index: int, chosen: np.ndarray, remaining: np.ndarray) -> np.ndarray:
        started = time.perf_counter()
        synthetic = views_scene(query_subset(self.query, chosen, self.view_size), self.views(chosen), "lens")
        members = self.active.ensemble_size if self.active.score == "ensemble" else 1
        cheap = self.render(query_subset(self.query, remaining, self.score_size))  # (M, h, w, 3)
        estimates = []
        for member in range(members):
            config = self.config.replace(train={"seed": self.config.train.seed + 7919 * member})
            trained = train_regressor(self.real, (synthetic,), config, self.folder / f"round{round_index}-{member}",
                                      resume=True, device=self.device, progress=False)
            estimates.append(trained.localize(cheap))
        covariance = np.mean([covariance_score(e) for e in estimates], axis=0)  # (M,)
        spread = translation_spread(np.stack([e.translation for e in estimates])) if members > 1 else None
        unit = self.query.metric_scale or 1.0
        true_error = np.linalg.norm(estimates[0].translation - self.query.poses[remaining, :3, 3], axis=1) * unit
        record = RoundScores(
            round=round_index, real_images=len(self.real.indices("train")), synthetic_images=len(chosen),
            members=members, steps=self.config.train.steps_per_epoch, candidates=len(remaining),
            score=self.active.score, median_true_error_m=float(np.median(true_error)),
            spearman_covariance=_spearman(covariance, true_error),
            spearman_ensemble=None if spread is None else _spearman(spread, true_error),
            seconds=round(time.perf_counter() - started, 1))
        self.records.append(record)
        self.log(f"  active round {round_index}: {len(chosen)} views so far, {len(remaining)} candidates scored; "
                 f"rho(covariance, error) {record.spearman_covariance:.2f}"
                 + ("" if spread is None else f", rho(ensemble, error) {record.spearman_ensemble:.2f}"))
        return spread if self.active.score == "ensemble" else covariance


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return float("nan")
    return float(spearmanr(a, b).statistic)


def pool_query(pool: CandidatePool, real: Scene, seed: int) -> PoseQuery:
    """One view per pool candidate, built as plan_virtual_views builds the uniform views' query."""
    return virtual_query(real, pool.poses, pool.nearest_train, seed)


@dataclass(frozen=True, eq=False)
class ActivePlan:
    """Active LENS's views, what chose them, and their renders."""

    plan: LensPlan
    """The virtual views as a LensPlan (plan.query names them virtual/000000.png ... in the order taken)."""
    placement: ActivePlacement
    """The pool and the rounds."""
    scorer: RegressorScorer
    """The round scorer (its records and the renders it kept)."""

    def images(self) -> np.ndarray:
        """(n, H, W, 3) every view at the views' size: the scorer's renders, the last round's rendered now."""
        return self.scorer.views(self.placement.pool_indices)

    def summary(self) -> dict:
        return {**self.plan.summary(), "placement": "active", "active_config": dataclasses.asdict(self.scorer.active),
                **self.placement.summary(), "score_rounds": [dataclasses.asdict(r) for r in self.scorer.records]}


def regressor_steps(config: RegressConfig, real_frames: int, synthetic_frames: int) -> int:
    """Optimiser steps of a run of `config`: epochs x steps_per_epoch, or x ceil(frames / batch) when that is None
    (lens_core.regress.data.MixedBatchSampler)."""
    per_epoch = config.train.steps_per_epoch or math.ceil((real_frames + synthetic_frames) / config.train.batch_size)
    return config.train.epochs * per_epoch


def plan_active_views(scene: Scene, volume: DensityVolume | None, config: LensConfig, active: ActivePlacementConfig,
                      regress_config: RegressConfig, render: RenderFn, view_size: tuple[int, int],
                      folder: str | Path, seed: int = 0, device: str | None = None,
                      log: Callable[[str], None] | None = None, should_stop: StopFn | None = None) -> ActivePlan:
    """Active LENS for the training frames of `scene`: the counterpart of plan_virtual_views with a built `volume`
    (None: no density pruning). view_size: (width, height) of the views; regress_config: the final regressor's;
    folder: the scorers' checkpoints (a rerun resumes them)."""
    train = scene.indices("train")
    if len(train) == 0:
        raise VirtualCameraError(f"scene {scene.name!r}: has no training frames")
    volume = volume if config.cameras.density_pruning else None
    count = virtual_camera_count(len(train), config.cameras.views_per_image)
    steps = active.scorer_steps or regressor_steps(regress_config, len(train), count)
    scorers: list[RegressorScorer] = []

    def scorer_for(pool: CandidatePool) -> RegressorScorer:
        scorers.append(RegressorScorer(scene, pool_query(pool, scene, seed), render, regress_config, active,
                                       view_size, folder, steps, device, log))
        return scorers[0]

    started = time.perf_counter()
    placement = generate_active_cameras(scene.poses[train], volume, config.cameras, active, scorer_for, count, seed,
                                        scene.metric_scale, should_stop)
    scorer = scorers[0]
    query = query_subset(scorer.query, placement.pool_indices)
    query = dataclasses.replace(query, names=tuple(VIRTUAL_NAME.format(index=i) for i in range(len(query))))
    plan = LensPlan(scene_name=scene.name, config=config, volume=volume, cameras=placement.cameras, query=query,
                    train_poses=scene.poses[train], test_centres=scene.camera_centres[scene.indices("test")],
                    metric_scale=scene.metric_scale, volume_seconds=0.0, camera_seconds=time.perf_counter() - started)
    return ActivePlan(plan=plan, placement=placement, scorer=scorer)
