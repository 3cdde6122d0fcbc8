"""`lens.poses`: LENS density volume and virtual cameras (sec. 3.2-3.4) from a NeRF-W checkpoint.

Stores the pose query under `jobs/{id}/poses.json`, the rest of the plan (Cambridge pose file, density volume,
summary) under `jobs/{id}/lens/` and its two figures under `jobs/{id}/plots/`.
"""

from __future__ import annotations

from celery import shared_task

from services.api.schemas.jobs import PoseSelection
from services.contracts import TaskName
from services.storage.keys import lens_output_key, plot_key, poses_key
from workers.base import JobContext, JobTask, Outcome
from workers.job_requests import checkpoint_location, pose_selection


def lens_config(selection: PoseSelection, train_count: int):
    """The lens_core LensConfig of a request: a paper preset or explicit parameters, and the camera count."""
    from lens_core.lens import lens_preset

    values: dict = {}
    if selection.preset is not None:
        name = selection.preset
    else:
        p = selection.parameters
        name = "indoor" if p.grid == "3d" else "outdoor"
        values = {
            "grid_dimensions": 3 if p.grid == "3d" else 2,
            "resolution": p.r_v,
            "density_threshold": p.t_sigma,
            "max_train_distance": p.d_max_m,
            "min_density_distance": p.d_sigma_m,
            "box_margin": p.e_max_m,
            "initial_ratio": float(p.r_0),
            "ratio_step": float(p.sigma_r),
            "rotation_range_deg": p.theta_deg,
        }
    if selection.n is not None:
        values["views_per_image"] = selection.n / max(train_count, 1)  # n = round(views_per_image x train)
    elif selection.ratio is not None:
        values["views_per_image"] = selection.ratio
    return lens_preset(name, **values)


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


@shared_task(base=JobTask, name=TaskName.poses.value, stage="poses")
def poses(ctx: JobContext) -> Outcome:
    """Progress: 0 of 1 while planning, 1 of 1 once the plan is stored."""
    from lens_core.lens import plan_virtual_views, save_plan
    from lens_core.nerf.checkpoint import load_checkpoint
    from lens_core.nerf.view_renderer import default_device, scene_sigma_fn

    selection = pose_selection(ctx.job)
    folder = ctx.services.files.fetch_prefix(checkpoint_location(ctx.job, ctx.store))
    scene = ctx.load_scene(ctx.job.scene_id)
    ctx.progress(0, 1)
    loaded = load_checkpoint(folder, device=default_device())
    config = lens_config(selection, len(scene.indices("train")))
    plan = plan_virtual_views(scene, scene_sigma_fn(loaded.model, loaded.bounds), config, seed=selection.seed,
                              progress=False)
    ctx.check_cancelled()
    with ctx.workdir() as work:
        files = save_plan(plan, work)
        pose_query_last = sorted(_plan_keys(ctx.job_id, files).items(), key=lambda item: item[0] == files.pose_query)
        for path, key in pose_query_last:
            with path.open("rb") as data:
                ctx.store.put_file(key, data)
    summary = plan.summary()
    ctx.info(f"{summary['virtual_cameras']} virtual cameras, {summary['dense_points']} dense points, "
             f"grid ratio {summary['grid_ratio']}")
    ctx.progress(1, 1)
    return Outcome.stage_done
