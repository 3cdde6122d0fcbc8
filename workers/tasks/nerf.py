"""`lens.nerf_train`: train a NeRF-W on the job's scene and store the checkpoint under `jobs/{id}/checkpoint/`.

A cancel stops training before its next step (the job store is asked at most every `cancel_check_interval_s`)."""

from __future__ import annotations

from celery import shared_task

from lens_core.stage_functions import train_nerf_stage
from services.domain.specs import NerfTrainJob, PipelineJob
from services.domain.stages import TaskName
from services.domain.vocabulary import Stage
from services.storage.keys import checkpoint_prefix
from workers.base import JobCancelled, JobContext, JobTask, Outcome
from workers.files import upload_folder
from workers.job_requests import nerf_spec, parse_request

CHECKPOINT_METADATA = "checkpoint.json"


@shared_task(base=JobTask, name=TaskName.nerf_train.value, stage=Stage.nerf_train)
def nerf_train(ctx: JobContext) -> Outcome:
    """Progress: 0 of the iterations at the start, all of them once the checkpoint is stored. The stage function
    is the embedded pipeline's (lens_core.stage_functions)."""
    config = nerf_spec(parse_request(ctx.job, NerfTrainJob, PipelineJob)).to_core()
    scene = ctx.load_scene(ctx.job.scene_id)
    ctx.progress(0, config.train.iterations)
    with ctx.workdir() as work:
        result = train_nerf_stage(scene, config, work / "checkpoint", progress=False, log=ctx.info,
                                  should_stop=ctx.cancel_requested).result
        if result.stopped:
            raise JobCancelled(ctx.job_id)
        ctx.check_cancelled()
        upload_folder(ctx.store, result.checkpoint, checkpoint_prefix(ctx.job_id), last=(CHECKPOINT_METADATA,))
    psnr = "n/a" if result.eval is None else f"{result.eval.psnr_db:.2f} dB"
    ctx.info(f"{result.steps} steps in {result.seconds:.1f} s ({result.rays_per_second:.0f} rays/s), PSNR {psnr}")
    ctx.progress(result.steps, config.train.iterations)
    return Outcome.stage_done
