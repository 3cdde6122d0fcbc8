"""`lens.validate_scene`: extract an uploaded scene archive, read it with lens_core and record its summary."""

from __future__ import annotations

import re

from celery import shared_task

from services.contracts import ValidateScenePayload
from services.db import Scene, utcnow
from services.domain.stages import TaskName
from services.domain.vocabulary import Stage, ValidationStatus
from workers.base import JobContext, JobFailure, JobTask, Outcome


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
    """A reader's message with the worker's cache paths cut down to paths inside the uploaded archive."""
    return re.sub(re.escape(cache_root) + r"/scenes/[^/\s]+/tree/", "", message)


@shared_task(base=JobTask, name=TaskName.validate_scene.value, stage=Stage.validate_scene,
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
