"""`lens.nerf_train`: train a NeRF-W on the job's scene and store the checkpoint under `jobs/{id}/checkpoint/`."""

from __future__ import annotations

import dataclasses

from celery import shared_task

from services.api.schemas.jobs import NerfParams
from services.contracts import TaskName
from services.storage.keys import checkpoint_prefix
from workers.base import JobContext, JobTask, Outcome
from workers.files import upload_folder
from workers.job_requests import nerf_params

NERF_PRESETS = {"vanilla": "paper", "small": "fast"}
"""API preset -> lens_core.nerf preset: the paper's NeRF-W, or the 4x64 MLP with an occupancy grid."""
CHECKPOINT_METADATA = "checkpoint.json"


def nerf_config(params: NerfParams):
    """The lens_core NerfConfig of a request (its preset, `steps` as the iteration count)."""
    from lens_core.nerf.config import preset

    config = preset(NERF_PRESETS[params.preset])
    train = dataclasses.replace(config.train, checkpoint_every=0)  # one checkpoint, at the end
    if params.steps is not None:
        train = dataclasses.replace(train, iterations=params.steps)
    return config.replace(train=train)


@shared_task(base=JobTask, name=TaskName.nerf_train.value, stage="nerf_train")
def nerf_train(ctx: JobContext) -> Outcome:
    """Progress: 0 of the iterations at the start, all of them once the checkpoint is stored."""
    from lens_core.nerf.train import train_nerf

    config = nerf_config(nerf_params(ctx.job))
    scene = ctx.load_scene(ctx.job.scene_id)
    ctx.progress(0, config.train.iterations)
    with ctx.workdir() as work:
        result = train_nerf(scene, config, work / "checkpoint", progress=False, log=ctx.info)
        ctx.check_cancelled()
        upload_folder(ctx.store, result.checkpoint, checkpoint_prefix(ctx.job_id), last=(CHECKPOINT_METADATA,))
    psnr = "n/a" if result.eval is None else f"{result.eval.psnr_db:.2f} dB"
    ctx.info(f"{result.steps} steps in {result.seconds:.1f} s ({result.rays_per_second:.0f} rays/s), PSNR {psnr}")
    ctx.progress(result.steps, config.train.iterations)
    return Outcome.stage_done
