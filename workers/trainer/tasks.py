"""`lens.train_regressor` (queue `train`): fit CoordiNet on real + synthetic views (LENS sec. 3.5), evaluate it
on the real scene's test split, and store the model (`jobs/{id}/regressor/`: the safetensors checkpoint and its
ONNX export `regressor.onnx`, lens_core.regress.export, which the API's localize route runs), the metrics
(`jobs/{id}/metrics.json`) and the error CDF plot (`jobs/{id}/plots/`). Progress is reported per epoch; a
cancel (or the stage's wall-time limit) stops training before the next step. Every
`LENS_REGRESSOR_CHECKPOINT_EVERY` epochs the checkpoint (weights, AdamW state, epoch counter) is stored as a resume
checkpoint (`workers.resume`); a stage sent again after its worker was lost continues from that epoch."""

from __future__ import annotations

import dataclasses

from celery import shared_task

from lens_core.stage_functions import train_regressor_stage
from services.domain.documents import RegressorMetrics
from services.domain.specs import PipelineJob, TrainRegressorJob
from services.domain.stages import TaskName
from services.domain.vocabulary import Stage
from services.storage.keys import metrics_key, plot_key, regressor_key
from workers.base import JobContext, JobTask, Outcome, keeps_resume_checkpoint
from workers.job_requests import parse_request, regressor_spec, synthetic_manifests
from workers.resume import ResumeCheckpoint
from workers.trainer.datasets import synthetic_scene

METADATA_FILE = "regress.json"
ONNX_FILE = "regressor.onnx"
PLOT_SUFFIX = ".png"


def metrics_document(ctx: JobContext, result, real, synthetic_keys: list[str], synthetic_frames: int
                     ) -> RegressorMetrics:
    """metrics.json: test-split errors (metres, degrees), the data used and the per-epoch history."""
    errors = result.test_errors
    config = result.config
    per_frame = {}
    if errors is not None:
        per_frame = {
            "frames": int(errors.translation_m.size), "median_translation_m": errors.median_translation_m,
            "median_rotation_deg": errors.median_rotation_deg, "translation_m": errors.translation_m.tolist(),
            "rotation_deg": errors.rotation_deg.tolist(),
        }
    return RegressorMetrics(
        job_id=ctx.job_id, scene_id=ctx.job.scene_id, split=config.train.eval_split,
        metric=real.metric_scale is not None, real_frames=len(real.indices("train")),
        synthetic_frames=synthetic_frames, synthetic_datasets=synthetic_keys, backbone=config.model.backbone,
        image_size=list(config.model.image_size), epochs=result.epoch,
        train_seconds=sum(record.seconds for record in result.history),
        history=[dataclasses.asdict(record) for record in result.history], **per_frame,
    )


def export_model(ctx: JobContext, folder) -> None:
    """Write the checkpoint's ONNX export into `folder` (uploaded with it). A failed export is logged and the job
    goes on: the trained checkpoint is kept, the localize route then answers 404 for this job."""
    from lens_core.regress import RegressError
    from lens_core.regress.export import export_onnx

    try:
        path = export_onnx(folder, folder / ONNX_FILE, scene_id=ctx.job.scene_id)
    except (RegressError, RuntimeError, ValueError) as exc:
        ctx.info(f"ONNX export failed, the job keeps the checkpoint only: {exc}")
        return
    ctx.info(f"exported {ONNX_FILE} ({path.stat().st_size} bytes)")


@shared_task(base=JobTask, name=TaskName.train_regressor.value, stage=Stage.train_regressor)
def train_regressor(ctx: JobContext) -> Outcome:
    """The stage function is the embedded pipeline's (lens_core.stage_functions), run once on real + LENS."""
    import torch

    request = parse_request(ctx.job, TrainRegressorJob, PipelineJob)
    real = ctx.load_scene(ctx.job.scene_id)
    keys = synthetic_manifests(ctx.job_id, request, ctx.store)
    synthetic = [synthetic_scene(ctx.services.files, ctx.store, key) for key in keys]
    frames = sum(len(scene) for scene in synthetic)
    config = regressor_spec(request).to_core(frames, cuda=torch.cuda.is_available())
    every = ctx.settings.regressor_checkpoint_every
    config = config.replace(train={"checkpoint_every": every})
    epochs = config.train.epochs
    resume = ResumeCheckpoint(ctx.store, ctx.job_id, Stage.train_regressor, METADATA_FILE)
    ctx.progress(0, epochs)
    with ctx.workdir() as work:
        folder = work / "regressor"

        def epoch_done(record) -> None:
            if record.epoch % every == 0 and record.epoch < epochs:  # end_epoch wrote this epoch's checkpoint
                resume.save(folder)
            ctx.progress(record.epoch, epochs)

        try:
            result = train_regressor_stage(real, synthetic, config, folder, progress=False, log=ctx.info,
                                           on_epoch=epoch_done, should_stop=ctx.cancel_requested,
                                           resume=resume.fetch(folder))
            if result.stopped:
                ctx.stop()
        except BaseException as exc:
            if not keeps_resume_checkpoint(exc):
                resume.drop()
            raise
        export_model(ctx, result.folder)
        files = sorted(result.folder.iterdir(), key=lambda path: (path.name == METADATA_FILE, path.name))
        for path in files:
            is_plot = path.suffix == PLOT_SUFFIX
            key = plot_key(ctx.job_id, path.name) if is_plot else regressor_key(ctx.job_id, path.name)
            with path.open("rb") as data:
                ctx.store.put_file(key, data)
    document = metrics_document(ctx, result, real, keys, frames)
    ctx.store.put_bytes(metrics_key(ctx.job_id), document.to_json(), "application/json")
    resume.drop()
    ctx.info(f"median {document.median_translation_m} m, {document.median_rotation_deg} deg on "
             f"{document.frames} {document.split} frames")
    return Outcome.stage_done
