"""The one function per stage of the LENS pipeline (lens_core.stage_graph.PIPELINE), shared by both executors.

The embedded executor (`lens pipeline`, `lens demo`: lens_core.pipeline) calls these in one process, handing each
stage what the stage before it left in memory; the farm's Celery tasks (workers.tasks.nerf, workers.tasks.lens,
workers.tasks.render, workers.trainer.tasks) call the same functions, each with what it fetched from object
storage, and keep the job-state and storage work to themselves. `STAGE_FUNCTIONS` names the function of each stage.

The heavy imports (torch and the science modules) are made inside the functions, so a worker's parent process can
import this module without torch (workers.render_cache).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

    from lens_core.active_lens import ActivePlan
    from lens_core.datasets import Scene
    from lens_core.events import ProgressFn
    from lens_core.lens.active import ActivePlacementConfig
    from lens_core.lens.plan import LensPlan, PlanFiles
    from lens_core.lens.pose_query import PoseQuery
    from lens_core.lens.presets import LensConfig
    from lens_core.nerf.config import NerfConfig
    from lens_core.nerf.density_grid import DensityGrid
    from lens_core.nerf.train import Trainer, TrainResult
    from lens_core.nerf.view_renderer import NerfRenderer, RenderedView
    from lens_core.regress.config import RegressConfig
    from lens_core.regress.streaming import SyntheticStream
    from lens_core.regress.train import EpochRecord, TrainedRegressor
    from lens_core.stopping import StopFn


@dataclass(frozen=True)
class NerfStageResult:
    """What `train_nerf_stage` leaves: the trained model in memory and the run's summary."""

    trainer: Trainer
    """The trainer: its `model`, `bounds` and `device` are the NeRF-W the next stages read."""
    result: TrainResult
    """Steps, wall time, throughput, held-out evaluation and the checkpoint written under the folder."""
    density_grid_seconds: float = 0.0
    """Wall seconds spent querying the density grid stored with the checkpoint (0: none, no occupancy grid)."""


DENSITY_GRID_FACTOR = 2
"""The density grid stored with a checkpoint has this many cells per occupancy-grid cell along each axis (128^3
for the fast preset's 64^3 grid): the renderer's cells each take the largest of 8 samples, and LENS reads cells
of (box edge / 128)."""


def train_nerf_stage(scene: Scene, config: NerfConfig, folder: Path, device: str | None = None,
                     progress: bool | None = False, log: Callable[[str], None] | None = None,
                     on_progress: ProgressFn | None = None, should_stop: StopFn | None = None,
                     resume: bool = False,
                     on_checkpoint: Callable[[int, Path], None] | None = None) -> NerfStageResult:
    """Stage `nerf_train`: NeRF-W on the scene's training frames for the step budget (or until the wall-time
    bound), evaluated on held-out ones, its checkpoint written to `folder`.

    on_progress(done, total): 0 of the iterations before training, each step of the projected total
    (lens_core.events.nerf_budget_progress), then the steps done of themselves; None: no reports. should_stop: asked
    before every step (lens_core.stopping); a stopped run keeps its checkpoint and says so in result.stopped.
    resume: continue from the checkpoint already in `folder` (its weights, Adam moments, random generator and step
    counter; a fresh run when there is none). on_checkpoint(step, folder): after every periodic checkpoint
    (`train.checkpoint_every` steps).
    """
    from lens_core.events import nerf_budget_progress
    from lens_core.nerf.checkpoint import METADATA_FILE
    from lens_core.nerf.train import Trainer

    if on_progress is not None:
        on_progress(0, config.train.iterations)
    if resume and (Path(folder) / METADATA_FILE).is_file():
        trainer = Trainer.resume(folder, scene, config, folder, device=device, progress=progress, log=log)
        if log is not None:
            log(f"resumed from step {trainer.step} of {config.train.iterations}")
    else:
        trainer = Trainer(scene, config, out=folder, device=device, progress=progress, log=log)
    result = trainer.fit(on_step=None if on_progress is None else nerf_budget_progress(config.train, on_progress),
                         should_stop=should_stop, on_checkpoint=on_checkpoint)
    grid_seconds = 0.0
    if trainer.model.occupancy is not None and not result.stopped:
        grid_seconds = store_density_grid(trainer.model, result.steps, config.train.seed, result.checkpoint)
    if on_progress is not None:
        on_progress(result.steps, result.steps)
    return NerfStageResult(trainer=trainer, result=result, density_grid_seconds=grid_seconds)


def store_density_grid(model, step: int, seed: int, folder: Path) -> float:
    """Query the static density once on DENSITY_GRID_FACTOR x the occupancy resolution and store it in the checkpoint
    folder (lens_core.nerf.density_grid); returns the seconds it took. The model keeps its trained occupancy, as
    load_checkpoint's default does."""
    import time

    from lens_core.nerf.density_grid import query_density_grid

    began = time.perf_counter()
    was_training = model.training
    grid = query_density_grid(model.eval(), DENSITY_GRID_FACTOR * model.occupancy.resolution, step=step, seed=seed)
    model.train(was_training)
    grid.save(folder)
    return time.perf_counter() - began


@dataclass(frozen=True)
class PosesStageResult:
    """What `poses_stage` leaves: the LENS plan and the files it was saved to."""

    plan: LensPlan
    """Density volume, virtual cameras and their pose query (plan.query)."""
    files: PlanFiles
    """The files `lens_core.lens.plan.save_plan` wrote (pose query, summary, Cambridge poses, figures)."""


def poses_stage(scene: Scene, model, bounds, config: LensConfig, folder: Path, seed: int,
                progress: bool | None = False, should_stop: StopFn | None = None,
                density_grid: DensityGrid | None = None) -> PosesStageResult:
    """Stage `poses`: the density volume from the NeRF-W's own static density, then the virtual cameras (LENS
    sec. 3.2-3.4), saved under `folder`. model, bounds: a NerfW and its SceneBounds (a trainer's or a loaded
    checkpoint's). density_grid: the density stored with the checkpoint (lens_core.nerf.density_grid), read by
    lookup instead of querying the network when its cells are fine enough (`volume_density`); None queries it.
    should_stop: asked before every density chunk and camera grid; raises lens_core.stopping.Stopped.
    """
    from lens_core.lens.plan import plan_virtual_views, save_plan

    sigma_fn, source = volume_density(model, bounds, density_grid, scene, config)
    plan = plan_virtual_views(scene, sigma_fn, config, seed=seed, progress=progress, should_stop=should_stop)
    return PosesStageResult(plan=plan, files=save_plan(plan, folder, extra_summary={"density_source": source}))


def volume_density(model, bounds, density_grid: DensityGrid | None, scene: Scene, config: LensConfig):
    """(sigma_fn per scene unit, source) of LENS's volume: the checkpoint's density grid by lookup when its cells are
    no coarser than the volume's (the lookup then loses nothing the volume could resolve), else the network's
    density; `source` says which, and why (summary.json's density_source)."""
    from lens_core.lens.volume import planned_grid
    from lens_core.nerf.view_renderer import scene_sigma_fn

    if density_grid is None:
        return scene_sigma_fn(model.eval(), bounds), "network"
    cell = density_grid.cell_edge_scene(bounds.normalization)
    spacing = planned_grid(scene.camera_centres[scene.indices("train")], config.volume, scene.metric_scale).spacing
    if cell <= spacing * (1 + 1e-9):
        return density_grid.scene_sigma_fn(bounds.normalization), "density_grid"
    return scene_sigma_fn(model.eval(), bounds), (
        f"network (the checkpoint's density grid has cells of {cell:.3g} scene units, coarser than the volume's "
        f"{spacing:.3g})")


@dataclass(frozen=True)
class ActivePosesStageResult:
    """What `active_poses_stage` leaves: the active plan, its files and the views it has already rendered."""

    active: ActivePlan
    """The plan (active.plan), the pool and rounds (active.placement), the scorer's records."""
    files: PlanFiles
    """The files save_plan wrote; summary.json also holds the rounds and their score measurements."""
    images: np.ndarray
    """(n, H, W, 3) every view rendered at the views' size, in the plan's order (no render stage needed)."""


def active_poses_stage(scene: Scene, model, bounds, config: LensConfig, active: ActivePlacementConfig,
                       regress_config: RegressConfig, view_size: tuple[int, int], folder: Path, seed: int,
                       chunk: int | None = None, device: str | None = None, progress: bool | None = False,
                       log: Callable[[str], None] | None = None, should_stop: StopFn | None = None,
                       density_grid: DensityGrid | None = None) -> ActivePosesStageResult:
    """Stage `poses` with placement "active" (issue #20): the density volume as `poses_stage` builds it, then the
    views placed in rounds where CoordiNet is least sure (lens_core.active_lens), rendered by the NeRF-W as they
    are chosen. view_size: (width, height) of the views; regress_config: the final regressor's (each round's
    scorer trains `active.scorer_steps` of it); the scorers' checkpoints go under folder/scorers; density_grid as in
    `poses_stage`."""
    import numpy as np
    import torch

    from lens_core.active_lens import plan_active_views
    from lens_core.lens.plan import save_plan
    from lens_core.lens.volume import build_density_volume
    from lens_core.nerf.view_renderer import NerfRenderer, default_chunk_rays, iter_pose_query

    model = model.eval()
    train = scene.indices("train")
    volume, source = None, "none (no density pruning)"
    if config.cameras.density_pruning:
        sigma_fn, source = volume_density(model, bounds, density_grid, scene, config)
        volume = build_density_volume(sigma_fn, scene.camera_centres[train], config.volume, scene.metric_scale,
                                      progress, None, should_stop)
    renderer = NerfRenderer(model, bounds, chunk=chunk or default_chunk_rays(next(model.parameters()).device),
                            device=device)

    def render(query) -> np.ndarray:
        with torch.no_grad():
            return np.stack([view.rgb for _, view in iter_pose_query(renderer, query)])

    result = plan_active_views(scene, volume, config, active, regress_config, render, view_size,
                               Path(folder) / "scorers", seed=seed, device=device, log=log, should_stop=should_stop)
    images = result.images()
    summary = result.summary()
    files = save_plan(result.plan, folder, extra_summary={
        "density_source": source,
        **{key: summary[key] for key in ("placement", "active_config", "rounds", "round_sizes", "pool_size",
                                         "pool_neighbour_distance", "score_rounds")}})
    return ActivePosesStageResult(active=result, files=files, images=images)


@dataclass(frozen=True)
class RenderViewsResult:
    """What `render_views_stage` did."""

    rendered: int
    """Views rendered (and handed to write_view)."""
    render_seconds: float
    """Wall seconds spent rendering, write_view excluded."""


def render_views_stage(renderer: NerfRenderer, query: PoseQuery, indices: Sequence[int],
                       write_view: Callable[[int, RenderedView], None]) -> RenderViewsResult:
    """Stage `render`: render the views of `query` at `indices`, in order, one in memory at a time, handing each
    to write_view(index, view) (which stores it). The embedded executor renders every index at once; the farm
    renders one chunk's range per task."""
    import time

    import torch

    render_seconds = 0.0
    with torch.no_grad():
        for index in indices:
            began = time.perf_counter()
            view = renderer.render_view(query.poses[index], query.intrinsics[index], query.appearance[index],
                                        where=f"view[{index}]")
            render_seconds += time.perf_counter() - began
            write_view(index, view)
    return RenderViewsResult(rendered=len(indices), render_seconds=render_seconds)


def train_regressor_stage(real: Scene, synthetic: Sequence[Scene], config: RegressConfig, folder: Path,
                          device: str | None = None, progress: bool | None = False,
                          log: Callable[[str], None] | None = None,
                          on_epoch: Callable[[EpochRecord], None] | None = None,
                          on_step: Callable[[int, int], None] | None = None,
                          should_stop: Callable[[], bool] | None = None, resume: bool = False,
                          stream: SyntheticStream | None = None) -> TrainedRegressor:
    """Stage `train_regressor`: CoordiNet on the real scene's training frames plus the synthetic scenes (LENS
    sec. 3.5), evaluated on the real test split, written to `folder` (lens_core.regress.train.train_regressor).
    The embedded executor runs it twice, real only and real + LENS, to compare them. resume: continue the checkpoint
    already in `folder` (weights, optimiser state and epoch; a fresh run when there is none). stream: synthetic
    views that arrive while it trains (the farm's streaming trainer, lens_core.regress.streaming)."""
    from lens_core.regress.train import train_regressor

    return train_regressor(real, synthetic, config, folder, resume=resume, device=device, progress=progress,
                           log=log, on_epoch=on_epoch, on_step=on_step, should_stop=should_stop, stream=stream)


STAGE_FUNCTIONS: Mapping[str, Callable] = MappingProxyType({
    "nerf_train": train_nerf_stage,
    "poses": poses_stage,
    "render": render_views_stage,
    "train_regressor": train_regressor_stage,
})
"""The function of each stage of lens_core.stage_graph.PIPELINE, by stage name, in the graph's order."""
