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
    from lens_core.datasets import Scene
    from lens_core.events import ProgressFn
    from lens_core.lens.plan import LensPlan, PlanFiles
    from lens_core.lens.pose_query import PoseQuery
    from lens_core.lens.presets import LensConfig
    from lens_core.nerf.config import NerfConfig
    from lens_core.nerf.train import Trainer, TrainResult
    from lens_core.nerf.view_renderer import NerfRenderer, RenderedView
    from lens_core.regress.config import RegressConfig
    from lens_core.regress.train import EpochRecord, TrainedRegressor
    from lens_core.stopping import StopFn


@dataclass(frozen=True)
class NerfStageResult:
    """What `train_nerf_stage` leaves: the trained model in memory and the run's summary."""

    trainer: Trainer
    """The trainer: its `model`, `bounds` and `device` are the NeRF-W the next stages read."""
    result: TrainResult
    """Steps, wall time, throughput, held-out evaluation and the checkpoint written under the folder."""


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
    if on_progress is not None:
        on_progress(result.steps, result.steps)
    return NerfStageResult(trainer=trainer, result=result)


@dataclass(frozen=True)
class PosesStageResult:
    """What `poses_stage` leaves: the LENS plan and the files it was saved to."""

    plan: LensPlan
    """Density volume, virtual cameras and their pose query (plan.query)."""
    files: PlanFiles
    """The files `lens_core.lens.plan.save_plan` wrote (pose query, summary, Cambridge poses, figures)."""


def poses_stage(scene: Scene, model, bounds, config: LensConfig, folder: Path, seed: int,
                progress: bool | None = False, should_stop: StopFn | None = None) -> PosesStageResult:
    """Stage `poses`: the density volume from the NeRF-W's own static density, then the virtual cameras (LENS
    sec. 3.2-3.4), saved under `folder`. model, bounds: a NerfW and its SceneBounds (a trainer's or a loaded
    checkpoint's). should_stop: asked before every density chunk and camera grid; raises lens_core.stopping.Stopped.
    """
    from lens_core.lens.plan import plan_virtual_views, save_plan
    from lens_core.nerf.view_renderer import scene_sigma_fn

    plan = plan_virtual_views(scene, scene_sigma_fn(model.eval(), bounds), config, seed=seed, progress=progress,
                              should_stop=should_stop)
    return PosesStageResult(plan=plan, files=save_plan(plan, folder))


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
                          should_stop: Callable[[], bool] | None = None, resume: bool = False) -> TrainedRegressor:
    """Stage `train_regressor`: CoordiNet on the real scene's training frames plus the synthetic scenes (LENS
    sec. 3.5), evaluated on the real test split, written to `folder` (lens_core.regress.train.train_regressor).
    The embedded executor runs it twice, real only and real + LENS, to compare them. resume: continue the checkpoint
    already in `folder` (weights, optimiser state and epoch; a fresh run when there is none)."""
    from lens_core.regress.train import train_regressor

    return train_regressor(real, synthetic, config, folder, resume=resume, device=device, progress=progress,
                           log=log, on_epoch=on_epoch, on_step=on_step, should_stop=should_stop)


STAGE_FUNCTIONS: Mapping[str, Callable] = MappingProxyType({
    "nerf_train": train_nerf_stage,
    "poses": poses_stage,
    "render": render_views_stage,
    "train_regressor": train_regressor_stage,
})
"""The function of each stage of lens_core.stage_graph.PIPELINE, by stage name, in the graph's order."""
