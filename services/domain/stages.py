"""The one registry of the farm's work: stage -> Celery task name -> queue, and the stage graph of each job kind.

    kind      stages                                   entry task
    pipeline  nerf_train -> poses -> render -> train_regressor   lens.pipeline (sends the first stage)
    render    render                                    lens.plan_render
    other     the stage named after the kind            the stage's task

A stage is opened by one task (`STAGE_TASKS`); the render stage goes on in `lens.render_chunk` tasks and ends in
`lens.finalize_render`. A streaming pipeline (`regressor.mode = "streaming"`) opens train_regressor beside render:
`lens.plan_render` sends it, the job's current stage stays render until rendering ends, and the trainer ends the
job after both (workers.trainer.tasks). The API sends tasks by name (`services.dispatch`) and never imports worker
code; the workers register their functions under the same names.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

from lens_core.stage_graph import PIPELINE_STAGES as CORE_PIPELINE_STAGES
from services.domain.vocabulary import JobKind, Stage, Vocabulary


class Queue(Vocabulary):
    """Celery queues: `gpu` for NeRF training and render chunks, `cpu` for the rest, `train` for CoordiNet."""

    gpu = "gpu"
    cpu = "cpu"
    train = "train"


class TaskName(Vocabulary):
    """Registered Celery task names."""

    validate_scene = "lens.validate_scene"
    nerf_train = "lens.nerf_train"
    poses = "lens.poses"
    plan_render = "lens.plan_render"
    render_chunk = "lens.render_chunk"
    finalize_render = "lens.finalize_render"
    train_regressor = "lens.train_regressor"
    pipeline = "lens.pipeline"


TASK_QUEUES: Mapping[TaskName, Queue] = MappingProxyType({
    TaskName.validate_scene: Queue.cpu,
    TaskName.nerf_train: Queue.gpu,
    TaskName.poses: Queue.cpu,
    TaskName.plan_render: Queue.cpu,
    TaskName.render_chunk: Queue.gpu,
    TaskName.finalize_render: Queue.cpu,
    TaskName.train_regressor: Queue.train,
    TaskName.pipeline: Queue.cpu,
})
"""The queue each task is sent to."""

STAGE_TASKS: Mapping[Stage, TaskName] = MappingProxyType({
    Stage.validate_scene: TaskName.validate_scene,
    Stage.nerf_train: TaskName.nerf_train,
    Stage.poses: TaskName.poses,
    Stage.render: TaskName.plan_render,
    Stage.train_regressor: TaskName.train_regressor,
})
"""The task that opens each stage. `plan_render` reads the poses, writes the render chunk ledger and fans out
`render_chunk` tasks; the last chunk triggers `finalize_render`, which closes the stage."""

PIPELINE_STAGES: tuple[Stage, ...] = tuple(Stage(name) for name in CORE_PIPELINE_STAGES)
"""Stages of a `pipeline` job, in order: the stage graph the embedded pipeline walks (lens_core.stage_graph)."""

KIND_STAGES: Mapping[JobKind, tuple[Stage, ...]] = MappingProxyType({
    JobKind.validate_scene: (Stage.validate_scene,),
    JobKind.nerf_train: (Stage.nerf_train,),
    JobKind.poses: (Stage.poses,),
    JobKind.render: (Stage.render,),
    JobKind.train_regressor: (Stage.train_regressor,),
    JobKind.pipeline: PIPELINE_STAGES,
})
"""The stage graph of each kind: its stages in order (a job's `job_stages` rows)."""

ENTRY_TASKS: Mapping[JobKind, TaskName] = MappingProxyType({
    **{kind: STAGE_TASKS[stages[0]] for kind, stages in KIND_STAGES.items()},
    JobKind.pipeline: TaskName.pipeline,
})
"""The task the API sends when a job of each kind is created: the first stage's task, except for a pipeline,
whose entry (`lens.pipeline`) marks the job running and sends its first stage."""


def stages_of(kind: JobKind | str) -> tuple[Stage, ...]:
    """The stages of a job of `kind`, in order."""
    return KIND_STAGES[JobKind(kind)]


def next_stage(kind: JobKind | str, stage: Stage | str | None) -> Stage | None:
    """The stage after `stage` in a job of `kind` (None: the job's entry, before its first stage); None when
    `stage` is the last one. Only a pipeline's entry task runs before its first stage."""
    stages = stages_of(kind)
    if stage is None:
        return stages[0] if JobKind(kind) == JobKind.pipeline else None
    if Stage(stage) not in stages:
        raise ValueError(f"stage: {stage} is not a stage of a {JobKind(kind)} job ({', '.join(stages)})")
    position = stages.index(Stage(stage))
    return stages[position + 1] if position + 1 < len(stages) else None


def stage_task_id(job_id: str, stage: Stage | str) -> str:
    """Task id of the task that opens a pipeline's `stage` (a job of any other kind opens it with its id)."""
    return f"{job_id}-{stage}"
