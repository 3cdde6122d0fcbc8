"""`lens.nerf_train`: train a NeRF-W on the job's scene and store the checkpoint under `jobs/{id}/checkpoint/`.

A cancel stops training before its next step (the job store is asked at most every `cancel_check_interval_s`), and
so does the stage's wall-time limit (the job then fails with `wall_time_exceeded`). Every
`LENS_NERF_CHECKPOINT_EVERY` steps the training state (weights, Adam moments, random generator, step counter) is
stored as a resume checkpoint (`workers.resume`); a stage sent again after its worker was lost continues from it.
"""

from __future__ import annotations

import dataclasses

from celery import shared_task

from lens_core.stage_functions import train_nerf_stage
from services.domain.specs import NerfTrainJob, PipelineJob
from services.domain.stages import TaskName
from services.domain.vocabulary import Stage
from services.storage.keys import checkpoint_prefix
from workers import jobstate
from workers.base import JobContext, JobTask, Outcome, keeps_resume_checkpoint
from workers.files import upload_folder
from workers.job_requests import nerf_spec, parse_request
from workers.resume import ResumeCheckpoint

CHECKPOINT_METADATA = "checkpoint.json"


@shared_task(base=JobTask, name=TaskName.nerf_train.value, stage=Stage.nerf_train)
def nerf_train(ctx: JobContext) -> Outcome:
    """Progress: 0 of the iterations at the start (the resumed step when resuming), the step of each resume
    checkpoint, all of them once the checkpoint is stored. The stage function is the embedded pipeline's
    (lens_core.stage_functions)."""
    config = nerf_spec(parse_request(ctx.job, NerfTrainJob, PipelineJob)).to_core()
    config = config.replace(train=dataclasses.replace(config.train,
                                                      checkpoint_every=ctx.settings.nerf_checkpoint_every))
    iterations = config.train.iterations
    scene = ctx.load_scene(ctx.job.scene_id)
    resume = ResumeCheckpoint(ctx.store, ctx.job_id, Stage.nerf_train, CHECKPOINT_METADATA)
    ctx.progress(0, iterations)

    def stored(step: int, folder) -> None:
        resume.save(folder)
        with ctx.session() as session:
            jobstate.set_progress(session, ctx.job_id, ctx.stage, step, iterations)

    with ctx.workdir() as work:
        folder = work / "checkpoint"
        resumed = resume.fetch(folder)
        try:
            result = train_nerf_stage(scene, config, folder, progress=False, log=ctx.info,
                                      should_stop=ctx.cancel_requested, resume=resumed, on_checkpoint=stored).result
            if result.stopped:
                ctx.stop()
            ctx.check_cancelled()
        except BaseException as exc:
            if not keeps_resume_checkpoint(exc):
                resume.drop()
            raise
        upload_folder(ctx.store, result.checkpoint, checkpoint_prefix(ctx.job_id), last=(CHECKPOINT_METADATA,))
    resume.drop()
    psnr = "n/a" if result.eval is None else f"{result.eval.psnr_db:.2f} dB"
    ctx.info(f"{result.steps} steps in {result.seconds:.1f} s ({result.rays_per_second:.0f} rays/s), PSNR {psnr}")
    ctx.progress(result.steps, iterations)
    return Outcome.stage_done
