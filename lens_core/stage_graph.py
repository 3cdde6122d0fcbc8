"""The LENS pipeline's stage graph (paper sec. 3), torch-free: the stages in order, as both pipelines name them.

The embedded pipeline (`lens pipeline`, `lens demo`: lens_core.pipeline) walks these stages in one process; the
farm's `pipeline` job walks the same ones on Celery (services.domain.stages builds its registry from this list).
Both executors run the same function for each stage: lens_core.stage_functions.STAGE_FUNCTIONS, by stage name.
Each stage's `name` is the farm's stage and the stage in events.jsonl, so one reader follows both; `step` is the
embedded pipeline's name for it in report.md.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PipelineStage:
    """One stage of the LENS pipeline."""

    name: str
    """The stage's name in the farm's job store and in events.jsonl."""
    step: str
    """The embedded pipeline's name of the stage (its StageRecord in report.md)."""


SCENE_STAGE = PipelineStage("scene", "scene")
"""The embedded demo's first stage: writing and reading back its toy scene (a farm scene is uploaded instead)."""

PIPELINE: tuple[PipelineStage, ...] = (
    PipelineStage("nerf_train", "nerf"),
    PipelineStage("poses", "lens"),
    PipelineStage("render", "render"),
    PipelineStage("train_regressor", "regress"),
)
"""NeRF-W training -> density volume + virtual cameras -> renders of the virtual views -> CoordiNet, in order."""

PIPELINE_STAGES: tuple[str, ...] = tuple(stage.name for stage in PIPELINE)
"""The stage names of PIPELINE, in order."""
