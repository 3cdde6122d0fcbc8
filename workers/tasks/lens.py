"""`lens.poses`: LENS density volume and virtual cameras (sec. 3.2-3.4) from a NeRF-W checkpoint.

Stores the pose query under `jobs/{id}/poses.json`, the rest of the plan (Cambridge pose file, density volume,
summary) under `jobs/{id}/lens/` and its two figures under `jobs/{id}/plots/`. A cancel stops the plan between
two chunks of density queries or two candidate grids of the cameras; so does the stage's wall-time limit (the job
then fails with `wall_time_exceeded`).
"""

from __future__ import annotations

from celery import shared_task

from lens_core.stage_functions import active_poses_stage, poses_stage
from services.domain.specs import PipelineJob, PosesJob
from services.domain.stages import TaskName
from services.domain.vocabulary import Stage
from services.storage.keys import lens_output_key, plot_key, poses_key
from workers.base import JobContext, JobTask, Outcome
from workers.job_requests import checkpoint_location, parse_request, poses_spec


def _plan_keys(job_id: str, files) -> dict:
    """Object key of each file `save_plan` wrote."""
    keys = {files.pose_query: poses_key(job_id), files.summary: lens_output_key(job_id, files.summary.name),
            files.cambridge_txt: lens_output_key(job_id, files.cambridge_txt.name),
            files.top_down_png: plot_key(job_id, files.top_down_png.name)}
    if files.volume is not None:
        keys[files.volume] = lens_output_key(job_id, files.volume.name)
    if files.density_slice_png is not None:
        keys[files.density_slice_png] = plot_key(job_id, files.density_slice_png.name)
    return keys


def _active_poses(ctx: JobContext, request: PipelineJob, scene, loaded, config, work, views: int):
    """Active placement for a pipeline job: the scorers train the pipeline's CoordiNet on views at its
    render.resolution (the render stage then renders the chosen views on the farm, as for uniform ones)."""
    import torch

    from lens_core.nerf.view_renderer import default_device

    resolution = request.render.resolution
    regress = request.regressor.to_core(views, cuda=torch.cuda.is_available())
    return active_poses_stage(scene, loaded.model, loaded.bounds, config, request.poses.active.to_core(), regress,
                              (resolution.width, resolution.height), work, seed=request.poses.seed,
                              device=str(default_device()), log=ctx.info, should_stop=ctx.cancel_requested,
                              density_grid=loaded.density_grid)


@shared_task(base=JobTask, name=TaskName.poses.value, stage=Stage.poses)
def poses(ctx: JobContext) -> Outcome:
    """Progress: 0 of 1 while planning, 1 of 1 once the plan is stored. The stage function is the embedded
    pipeline's (lens_core.stage_functions)."""
    from lens_core.nerf.checkpoint import load_checkpoint
    from lens_core.nerf.view_renderer import default_device
    from lens_core.stopping import Stopped

    request = parse_request(ctx.job, PosesJob, PipelineJob)
    selection = poses_spec(request)
    folder = ctx.services.files.fetch_prefix(checkpoint_location(ctx.job_id, request, ctx.store))
    scene = ctx.load_scene(ctx.job.scene_id)
    ctx.progress(0, 1)
    loaded = load_checkpoint(folder, device=default_device())
    train_count = len(scene.indices("train"))
    config = selection.to_core(train_count)
    with ctx.workdir() as work:
        try:
            if selection.placement == "active":  # a pipeline job (PosesJob refuses it): its render and regressor
                staged = _active_poses(ctx, request, scene, loaded, config, work, selection.view_count(train_count))
                plan, files = staged.active.plan, staged.files
            else:
                staged = poses_stage(scene, loaded.model, loaded.bounds, config, work, seed=selection.seed,
                                     progress=False, should_stop=ctx.cancel_requested,
                                     density_grid=loaded.density_grid)
                plan, files = staged.plan, staged.files
        except Stopped as stopped:
            ctx.stop(str(stopped))
        ctx.check_cancelled()
        pose_query_last = sorted(_plan_keys(ctx.job_id, files).items(), key=lambda item: item[0] == files.pose_query)
        for path, key in pose_query_last:
            with path.open("rb") as data:
                ctx.store.put_file(key, data)
    summary = plan.summary()
    ctx.info(f"{summary['virtual_cameras']} virtual cameras, {summary['dense_points']} dense points, "
             f"grid ratio {summary['grid_ratio']}")
    ctx.progress(1, 1)
    return Outcome.stage_done
