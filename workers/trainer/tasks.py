"""`lens.train_regressor` (queue `train`): fit CoordiNet on real + synthetic views (LENS sec. 3.5), evaluate it
on the real scene's test split, and store the model (`jobs/{id}/regressor/`: the safetensors checkpoint and its
ONNX export `regressor.onnx`, lens_core.regress.export, which the API's localize route runs), the metrics
(`jobs/{id}/metrics.json`) and the error CDF plot (`jobs/{id}/plots/`). Progress is reported per epoch; a
cancel (or the stage's wall-time limit) stops training before the next step. Every
`LENS_REGRESSOR_CHECKPOINT_EVERY` epochs the checkpoint (weights, AdamW state, epoch counter) is stored as a resume
checkpoint (`workers.resume`); a stage sent again after its worker was lost continues from that epoch.

A streaming pipeline (`regressor.mode = "streaming"`) opens this stage beside its render stage (`lens.plan_render`
sends it): the trainer starts on the real images and takes each render chunk once it is finalised
(workers.trainer.streaming), with the batch run's steps; the last `final_share` of them waits for the complete
dataset, and the stage ends only after the render stage succeeded. metrics.json's `timeline` records, in both
modes, when the first usable regressor checkpoint (an epoch's weights, config and pose normalisation, stored as
the resume checkpoint) existed and when the last view landed."""

from __future__ import annotations

import dataclasses
import json
import time

from celery import shared_task

from lens_core.stage_functions import train_regressor_stage
from services.domain.documents import RegressorMetrics, TrainingTimeline
from services.domain.specs import PipelineJob, TrainRegressorJob, streams
from services.domain.stages import TaskName
from services.domain.vocabulary import JobState, Stage
from services.storage import ObjectNotFound
from services.storage.keys import dataset_manifest_key, metrics_key, plot_key, regressor_key, resume_prefix
from workers import jobstate
from workers.base import JobContext, JobTask, Outcome, keeps_resume_checkpoint
from workers.job_requests import parse_request, regressor_spec, synthetic_manifests
from workers.resume import ResumeCheckpoint
from workers.trainer.datasets import synthetic_scene
from workers.trainer.streaming import ChunkStream

METADATA_FILE = "regress.json"
ONNX_FILE = "regressor.onnx"
PLOT_SUFFIX = ".png"
MILESTONES_FILE = "milestones.json"
"""Beside the resume slots: when the first checkpoint was stored, kept across a resumed attempt."""
STREAM_POLL_S = 1.0
"""How often a waiting streaming trainer looks for new chunks, seconds."""


class TrainerTask(JobTask):
    """The train_regressor stage: beside the render stage when the pipeline streams and rendering goes on."""

    def starts_beside(self, ctx: JobContext) -> bool:
        return streams(parse_request(ctx.job, TrainRegressorJob, PipelineJob)) and \
            ctx.job.stages.get(Stage.render) != JobState.succeeded


class Milestones:
    """The first checkpoint's time, stored under the stage's resume prefix (so a resumed attempt keeps it)."""

    def __init__(self, ctx: JobContext) -> None:
        self.ctx = ctx
        self.key = resume_prefix(ctx.job_id, Stage.train_regressor) + MILESTONES_FILE
        try:
            self.first_checkpoint_at = json.loads(ctx.store.get_bytes(self.key)).get("first_checkpoint_at")
        except (ObjectNotFound, ValueError):
            self.first_checkpoint_at = None

    def checkpoint_stored(self) -> None:
        if self.first_checkpoint_at is None:
            self.first_checkpoint_at = time.time()
            data = json.dumps({"first_checkpoint_at": self.first_checkpoint_at}).encode()
            self.ctx.store.put_bytes(self.key, data, "application/json")


def last_view_at(ctx: JobContext) -> float | None:
    """When the job's own last render chunk finished (None for a train_regressor job: its views are other jobs')."""
    with ctx.session() as session:
        finished = jobstate.last_chunk_finished_at(session, ctx.job_id)
    return None if finished is None else finished.timestamp()


def metrics_document(ctx: JobContext, result, real, synthetic_keys: list[str], synthetic_frames: int,
                     timeline: TrainingTimeline) -> RegressorMetrics:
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
        history=[dataclasses.asdict(record) for record in result.history], timeline=timeline, **per_frame,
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


@shared_task(base=TrainerTask, name=TaskName.train_regressor.value, stage=Stage.train_regressor)
def train_regressor(ctx: JobContext) -> Outcome:
    """The stage function is the embedded pipeline's (lens_core.stage_functions), run once on real + LENS: on the
    finished dataset, or (streaming) on the chunks as they are finalised."""
    import torch

    started_at = time.time()
    request = parse_request(ctx.job, TrainRegressorJob, PipelineJob)
    spec = regressor_spec(request)
    real = ctx.load_scene(ctx.job.scene_id)
    stream = None
    if streams(request):
        stream = ChunkStream.open(ctx, spec.final_share, STREAM_POLL_S)
        keys, synthetic, frames = [dataset_manifest_key(ctx.job_id)], [], stream.planned_frames
    else:
        keys = synthetic_manifests(ctx.job_id, request, ctx.store)
        synthetic = [synthetic_scene(ctx.services.files, ctx.store, key) for key in keys]
        frames = sum(len(scene) for scene in synthetic)
    config = spec.to_core(frames, cuda=torch.cuda.is_available())
    every = ctx.settings.regressor_checkpoint_every
    config = config.replace(train={"checkpoint_every": every})
    epochs = config.train.epochs
    resume = ResumeCheckpoint(ctx.store, ctx.job_id, Stage.train_regressor, METADATA_FILE)
    milestones = Milestones(ctx)
    ctx.progress(0, epochs)
    with ctx.workdir() as work:
        folder = work / "regressor"

        def epoch_done(record) -> None:
            if record.epoch % every == 0 and record.epoch < epochs:  # end_epoch wrote this epoch's checkpoint
                resume.save(folder)
                milestones.checkpoint_stored()
            ctx.progress(record.epoch, epochs)

        try:
            result = train_regressor_stage(real, synthetic, config, folder, progress=False, log=ctx.info,
                                           on_epoch=epoch_done, should_stop=ctx.cancel_requested,
                                           resume=resume.fetch(folder), stream=stream)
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
    milestones.checkpoint_stored()  # a run of one epoch stores its first checkpoint here
    timeline = TrainingTimeline(
        mode=spec.mode, started_at=started_at, first_checkpoint_at=milestones.first_checkpoint_at,
        last_view_at=last_view_at(ctx), finished_at=time.time(),
        dataset_versions=[] if stream is None else stream.versions,
    )
    synthetic_frames = frames if stream is None else sum(stream.taken.values())
    document = metrics_document(ctx, result, real, keys, synthetic_frames, timeline)
    ctx.store.put_bytes(metrics_key(ctx.job_id), document.to_json(), "application/json")
    resume.drop()
    ctx.info(f"median {document.median_translation_m} m, {document.median_rotation_deg} deg on "
             f"{document.frames} {document.split} frames")
    return Outcome.stage_done
