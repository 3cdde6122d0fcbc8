"""`lens.validate_scene`: extract an uploaded scene archive, read it with lens_core and record its summary."""

from __future__ import annotations

import logging
import re

from celery import shared_task
from celery.exceptions import Retry
from sqlalchemy import update

from services.contracts import ValidateScenePayload
from services.db import Scene, utcnow
from services.domain.stages import TaskName
from services.domain.vocabulary import ErrorReason, Stage, ValidationStatus
from workers.base import JobCancelled, JobContext, JobFailure, JobTask, Outcome, WaitForDependencies, error_reason

log = logging.getLogger("lens.workers")


def _record(ctx: JobContext, scene_id: str, **values) -> None:
    with ctx.session() as session:
        scene = session.get(Scene, scene_id)
        if scene is None:
            raise JobFailure("input_missing", f"scene {scene_id} was deleted during its validation")
        for name, value in values.items():
            setattr(scene, name, value)
        scene.validated_at = utcnow()


def check_camera_sizes(scene, max_pixels: int) -> None:
    """Refuse cameras larger than the image pixel limit (a scene file can claim any resolution for its images)."""
    from lens_core.datasets import SceneError

    for name, camera in zip(scene.image_names, scene.intrinsics, strict=True):
        pixels = camera.width * camera.height
        if pixels > max_pixels:
            raise SceneError(f"{name}: camera of {camera.width}x{camera.height} = {pixels} pixels exceeds the limit "
                             f"of {max_pixels} (LENS_MAX_IMAGE_PIXELS)")


def archive_relative(message: str, cache_root: str) -> str:
    """A reader's message with the worker's cache paths cut down to paths inside the uploaded archive: the
    extracted tree (`<cache>/scenes/<id>/tree/`, or the staging folder `<cache>/tmp/<fetch>/scene/tree/` while it is
    extracted) is cut off, so a member is named as in the archive; any other path of the worker's cache or a
    temporary folder left in the message becomes `<worker>` (a worker's paths are nobody's business)."""
    root = re.escape(cache_root.rstrip("/"))
    message = re.sub(root + r"/(?:scenes/[^/\s'\"]+|tmp/[^/\s'\"]+/scene)/tree(?:/|(?=[\s'\":]|$))", "", message)
    message = re.sub(root + r"[^\s'\":]*", "<worker>", message)
    return re.sub(r"(?<![\w.])/tmp/[^\s'\":]*", "<worker>", message)


def _mark_invalid(ctx: JobContext, scene_id: str, problem: str) -> None:
    """The scene is invalid with `problem`, unless its validation already ended (valid or invalid)."""
    with ctx.session() as session:
        session.execute(
            update(Scene)
            .where(Scene.id == scene_id, Scene.validation_status == ValidationStatus.pending.value)
            .values(validation_status=ValidationStatus.invalid.value, validation_error=problem, validated_at=utcnow())
        )


class ValidateSceneTask(JobTask):
    """`lens.validate_scene`: however the job ends in failure (a reader's error, a bug, the store or the database
    unreachable past the retries), the scene ends `invalid` with the reason, never `pending` for ever."""

    def failed(self, ctx: JobContext, failure: JobFailure) -> None:
        super().failed(ctx, failure)
        scene_id = getattr(ctx.payload, "scene_id", None)
        if scene_id is not None:
            problem = archive_relative(failure.message, str(ctx.services.files.root))
            _mark_invalid(ctx, scene_id, problem)


@shared_task(base=ValidateSceneTask, name=TaskName.validate_scene.value, stage=Stage.validate_scene,
             payload_model=ValidateScenePayload)
def validate_scene(ctx: JobContext) -> Outcome:
    """Fill the scene record: frames, split sizes, bounds of the training camera centres, metric scale."""
    from lens_core.datasets import SceneError
    from services.archives import ArchiveError

    scene_id = ctx.payload.scene_id
    ctx.progress(0, 1)
    cache = str(ctx.services.files.root)
    try:
        scene = ctx.load_scene(scene_id)
        check_camera_sizes(scene, ctx.settings.max_image_pixels)
        summary = scene.summary()
    except (SceneError, ArchiveError) as exc:
        problem = archive_relative(str(exc), cache)
        _record(ctx, scene_id, validation_status=ValidationStatus.invalid.value, validation_error=problem)
        raise JobFailure("scene_invalid", problem) from None
    except (JobFailure, JobCancelled, WaitForDependencies, Retry):
        raise
    except Exception as exc:
        reason = error_reason(exc)
        if reason is None:
            raise  # the store or the database unreachable: retried, then `failed` marks the scene invalid
        # Any other error reading the scene (its archive gone from the store, a reader's bug on odd input): the
        # scene is invalid with the reason, the worker's paths cut out; the job fails with the error's reason.
        problem = archive_relative(f"could not be read: {type(exc).__name__}: {exc}", cache)
        _record(ctx, scene_id, validation_status=ValidationStatus.invalid.value, validation_error=problem)
        if reason == ErrorReason.worker_error:
            log.exception("validate_scene %s: unexpected error", scene_id)
        raise JobFailure(reason.value, problem) from None
    train = scene.indices("train")
    centres = scene.camera_centres[train if len(train) else slice(None)]
    _record(
        ctx,
        scene_id,
        validation_status=ValidationStatus.valid.value,
        validation_error=None,
        frames=summary["frames"],
        split_sizes=summary["splits"],
        bounds={"min": centres.min(axis=0).tolist(), "max": centres.max(axis=0).tolist()},
        metric_scale=scene.metric_scale,
    )
    ctx.progress(1, 1)
    return Outcome.stage_done
