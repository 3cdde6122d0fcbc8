"""`lens.pipeline`: the entry of a `pipeline` job. It marks the job running and sends its first stage; each
stage's task sends the next one when it finishes (nerf_train -> poses -> render -> train_regressor)."""

from __future__ import annotations

from celery import shared_task

from services.domain.stages import TaskName
from workers.base import JobContext, JobTask, Outcome


@shared_task(base=JobTask, name=TaskName.pipeline.value, stage=None)
def pipeline(ctx: JobContext) -> Outcome:
    """Nothing to compute: `Outcome.stage_done` with no stage makes the base task send the first stage."""
    return Outcome.stage_done
